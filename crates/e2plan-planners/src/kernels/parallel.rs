//! Deterministic parallel work over rows and edges: fixed chunks (a function of the sizes,
//! never of the thread count), partial results combined in chunk order, and output buffers
//! built in parallel without a serial zero-fill.

use std::mem::MaybeUninit;
use std::ops::Range;

use rayon::prelude::*;

use crate::batch::EdgeIndex;

/// A piece of the rows for one task; with edges, whole nodes' runs (`nodes`).
pub(crate) struct Chunk {
    pub(crate) rows: Range<usize>,
    pub(crate) nodes: Range<usize>,
}

/// At most this many chunks, of at least [`MIN_CHUNK_ROWS`] rows: a function of the sizes
/// only (not of the thread count), so that every sum is taken in the same order on every
/// machine and run — training is bit-for-bit reproducible.
pub(crate) const MAX_CHUNKS: usize = 8;
const MIN_CHUNK_ROWS: usize = 1024;

/// The chunks of work whose results do not depend on where the rows are cut (every row or
/// node computed on its own, nothing summed across chunks): as many as for sums, but of at
/// least this many rows, so that one small graph's rows are shared by the cores too.
const MIN_OWN_ROWS: usize = 128;

/// Rows `0..rows` in at most [`MAX_CHUNKS`] pieces of at least [`MIN_CHUNK_ROWS`] rows.
pub(crate) fn row_chunks(rows: usize) -> Vec<Chunk> {
    row_pieces(rows, MIN_CHUNK_ROWS)
}

/// [`row_chunks`] for work whose results do not depend on the cuts ([`MIN_OWN_ROWS`]).
pub(crate) fn own_row_chunks(rows: usize) -> Vec<Chunk> {
    row_pieces(rows, MIN_OWN_ROWS)
}

fn row_pieces(rows: usize, min: usize) -> Vec<Chunk> {
    let pieces = (rows / min).clamp(1, MAX_CHUNKS);
    (0..pieces)
        .map(|p| Chunk {
            rows: p * rows / pieces..(p + 1) * rows / pieces,
            nodes: 0..0,
        })
        .filter(|c| !c.rows.is_empty())
        .collect()
}

/// The edges in at most [`MAX_CHUNKS`] pieces of whole nodes' runs, of about equal numbers
/// of edges (the rule of [`row_chunks`]).
pub(crate) fn edge_chunks(e: &EdgeIndex) -> Vec<Chunk> {
    edge_pieces(e, MIN_CHUNK_ROWS)
}

/// [`edge_chunks`] for work whose results do not depend on the cuts ([`MIN_OWN_ROWS`]).
pub(crate) fn own_edge_chunks(e: &EdgeIndex) -> Vec<Chunk> {
    edge_pieces(e, MIN_OWN_ROWS)
}

fn edge_pieces(e: &EdgeIndex, min: usize) -> Vec<Chunk> {
    let (n, rows) = (e.num_nodes(), e.num_edges());
    let pieces = (rows / min).clamp(1, MAX_CHUNKS);
    let mut out = Vec::new();
    let mut start = 0;
    for p in 1..=pieces {
        let end = if p == pieces {
            n
        } else {
            e.offsets.partition_point(|&o| o < p * rows / pieces).min(n)
        };
        if end > start {
            out.push(Chunk {
                rows: e.offsets[start]..e.offsets[end],
                nodes: start..end,
            });
            start = end;
        }
    }
    out
}

/// Per-node sums that a chunk of edges scatters to the edges' sources: `width` values for
/// each node of `first..first + rows.len() / width`, the only nodes the chunk touches (its
/// destinations are whole graphs' nodes, whose sources are the same graphs' nodes), so that
/// a chunk neither zeroes nor hands on the rest of a `[nodes, width]` buffer.
pub(crate) struct NodeRows {
    first: usize,
    width: usize,
    rows: Vec<f32>,
}

impl NodeRows {
    /// Zeroed rows for the sources of `chunk`'s edges (none for an empty chunk).
    pub(crate) fn for_sources(e: &EdgeIndex, chunk: &Chunk, width: usize) -> Self {
        let sources = &e.src[chunk.rows.clone()];
        let (lo, hi) = sources.iter().fold((usize::MAX, 0), |(lo, hi), &j| {
            (lo.min(j as usize), hi.max(j as usize + 1))
        });
        let first = lo.min(hi);
        Self {
            first,
            width,
            rows: vec![0.0; (hi - first) * width],
        }
    }

    /// Node `j`'s row (`j` among the sources the rows were made for).
    pub(crate) fn row(&mut self, j: usize) -> &mut [f32] {
        let r = (j - self.first) * self.width;
        &mut self.rows[r..r + self.width]
    }

    /// Node `i`'s row, if the chunk touched it.
    fn get(&self, i: usize) -> Option<&[f32]> {
        let r = i.checked_sub(self.first)? * self.width;
        self.rows.get(r..r + self.width)
    }
}

/// The `[nodes, width]` sum of the chunks' [`NodeRows`], added in chunk order, the nodes
/// shared out among the threads. The same bits as adding full-size buffers in chunk order
/// ([`add_into`]): the rows a chunk does not touch would add `+0.0`, which changes no sum of
/// terms accumulated from `+0.0` (such a sum is never `−0.0`).
pub(crate) fn sum_node_rows(nodes: usize, width: usize, parts: &[NodeRows]) -> Vec<f32> {
    let pieces = own_row_chunks(nodes);
    let (sum, _) = par_rows(width, pieces.iter().map(|p| p.rows.len()), |p, out| {
        for (i, o) in pieces[p].rows.clone().zip(out) {
            for row in parts.iter().filter_map(|part| part.get(i)) {
                o.iter_mut().zip(row).for_each(|(o, x)| *o += x);
            }
        }
    });
    sum
}

/// `a += b`, element-wise (partial results are combined in chunk order, never in the order
/// rayon's threads finish).
pub(crate) fn add_into<T: Copy + std::ops::AddAssign>(mut a: Vec<T>, b: Vec<T>) -> Vec<T> {
    a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
    a
}

/// The rows of one piece of a buffer under construction, each zeroed as it is handed out.
pub(crate) struct ZeroedRows<'a> {
    rest: &'a mut [MaybeUninit<f32>],
    width: usize,
}

impl<'a> ZeroedRows<'a> {
    /// The next `rows` rows (fewer at the end) as one zeroed block.
    pub(crate) fn block(&mut self, rows: usize) -> &'a mut [f32] {
        let len = rows.saturating_mul(self.width).min(self.rest.len());
        let (block, rest) = std::mem::take(&mut self.rest).split_at_mut(len);
        self.rest = rest;
        for x in block.iter_mut() {
            x.write(0.0);
        }
        // SAFETY: every element of `block` was initialised just above.
        unsafe { &mut *(block as *mut [MaybeUninit<f32>] as *mut [f32]) }
    }
}

impl<'a> Iterator for ZeroedRows<'a> {
    type Item = &'a mut [f32];

    fn next(&mut self) -> Option<&'a mut [f32]> {
        if self.rest.is_empty() || self.width == 0 {
            return None;
        }
        Some(self.block(1))
    }
}

/// A `[rows, width]` buffer built in parallel, piece `p` of `lengths[p]` consecutive rows
/// by `fill(p, rows)` (rows come zeroed, in order), with what each `fill` returns, in piece
/// order. Unlike `vec![0.0; n]` and a split, nothing is zeroed serially before the parallel
/// work: each row is zeroed by the task that writes it, while it is in that core's cache (the
/// serial zero-fill of the kernels' 50 MB edge buffers was a visible share of a step).
pub(crate) fn par_rows<T: Send>(
    width: usize,
    lengths: impl Iterator<Item = usize>,
    fill: impl Fn(usize, &mut ZeroedRows<'_>) -> T + Sync,
) -> (Vec<f32>, Vec<T>) {
    let lengths: Vec<usize> = lengths.collect();
    let total = lengths.iter().sum::<usize>() * width;
    let mut out = Vec::<f32>::with_capacity(total);
    let results = {
        let mut rest = &mut out.spare_capacity_mut()[..total];
        let mut pieces = Vec::with_capacity(lengths.len());
        for len in lengths {
            let (head, tail) = rest.split_at_mut(len * width);
            pieces.push(head);
            rest = tail;
        }
        pieces
            .into_par_iter()
            .enumerate()
            .map(|(p, piece)| {
                let mut rows = ZeroedRows { rest: piece, width };
                let result = fill(p, &mut rows);
                rows.for_each(drop); // rows `fill` did not take are zeros too
                result
            })
            .collect::<Vec<T>>()
    };
    // SAFETY: the pieces cover all `total` elements, and every row of every piece was
    // zeroed when handed out or after `fill` returned.
    unsafe { out.set_len(total) };
    (out, results)
}

#[cfg(test)]
mod tests {
    use super::{EdgeIndex, NodeRows, add_into, edge_chunks, sum_node_rows};

    /// Each chunk scattering into its own sources' rows, summed in chunk order, gives the
    /// bits of one full-size buffer per chunk added in chunk order (what the kernels did
    /// before): on a batch whose chunks cut graphs in two (so that chunks share sources),
    /// with negative zeros and terms that cancel among the values.
    #[test]
    fn own_source_rows_sum_to_the_bits_of_full_buffers() {
        let (graphs, size, width) = (40, 60, 3);
        let n = graphs * size;
        let mut state = 7u64;
        let mut draw = move || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (state >> 33) as usize
        };
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        for g in 0..graphs {
            for i in 0..size {
                for _ in 0..7 {
                    src.push((g * size + draw() % size) as i64);
                    dst.push((g * size + i) as i64);
                }
            }
        }
        let edges = EdgeIndex::new(n, &src, &dst);
        let chunks = edge_chunks(&edges);
        assert!(chunks.len() > 1, "{} chunk(s)", chunks.len());
        let term = |r: usize, k: usize| match (r + k) % 5 {
            0 => -0.0,
            1 => 0.1 * r as f32,
            2 => -0.1 * r as f32,
            _ => ((r * 31 + k * 7) % 97) as f32 / 13.0 - 3.0,
        };
        let (mut full, mut own) = (Vec::new(), Vec::new());
        for chunk in &chunks {
            let mut f = vec![0f32; n * width];
            let mut o = NodeRows::for_sources(&edges, chunk, width);
            for r in chunk.rows.clone() {
                let j = edges.src[r] as usize;
                for k in 0..width {
                    f[j * width + k] += term(r, k);
                    o.row(j)[k] += term(r, k);
                }
            }
            assert!(o.rows.len() < n * width, "a chunk holds only its sources");
            full.push(f);
            own.push(o);
        }
        let bits = |v: Vec<f32>| v.into_iter().map(f32::to_bits).collect::<Vec<_>>();
        let expected = full.into_iter().reduce(add_into).unwrap();
        assert_eq!(bits(sum_node_rows(n, width, &own)), bits(expected));
        assert_eq!(sum_node_rows(5, 2, &[]), vec![0.0; 10], "no chunks: zeros");
    }
}
