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
const MAX_CHUNKS: usize = 8;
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

impl<'a> Iterator for ZeroedRows<'a> {
    type Item = &'a mut [f32];

    fn next(&mut self) -> Option<&'a mut [f32]> {
        if self.rest.is_empty() || self.width == 0 {
            return None;
        }
        let (row, rest) = std::mem::take(&mut self.rest).split_at_mut(self.width);
        self.rest = rest;
        for x in row.iter_mut() {
            x.write(0.0);
        }
        // SAFETY: every element of `row` was initialised just above.
        Some(unsafe { &mut *(row as *mut [MaybeUninit<f32>] as *mut [f32]) })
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
