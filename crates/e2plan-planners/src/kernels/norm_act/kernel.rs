//! The kernel itself on host buffers: the normalisation statistics, the forward pass and the
//! hand-written backward, each over the fixed chunks of [`crate::kernels::parallel`].

use std::mem::MaybeUninit;
use std::ops::Range;
use std::sync::Arc;

use burn::backend::flex::FlexTensor;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use super::pointwise::{EluFn, Pointwise, ReluFn};
use super::rows::{self as row, Constants, Set, Sum};
use super::{Activation, NormInput, NormParams};
use crate::batch::{EdgeIndex, GraphBatch};
use crate::kernels::dispatch::flex_tensor;
use crate::kernels::matmul::{self, Product, Read};
use crate::kernels::parallel::{
    Chunk, NodeRows, add_into, edge_chunks, own_edge_chunks, own_row_chunks, par_rows, row_chunks,
    sum_node_rows,
};

/// What a kernel call computes, independent of the tensors.
#[derive(Clone, Debug)]
pub(super) struct Spec {
    /// Rows of the normalisation.
    pub(super) rows: usize,
    pub(super) channels: usize,
    pub(super) field_dim: usize,
    pub(super) epsilon: f64,
    pub(super) act: Activation,
    /// `Some` when the rows are edges gathered from node tensors.
    pub(super) gather: Option<Arc<EdgeIndex>>,
    /// `Some` when the output is summed into the destination nodes.
    pub(super) sum: Option<Arc<EdgeIndex>>,
    /// Whether the dense input has a bias.
    pub(super) bias: bool,
    pub(super) gamma: Vec<f32>,
    pub(super) beta: Vec<f32>,
    pub(super) running: Option<(Vec<f32>, Vec<f32>)>,
}

impl Spec {
    fn edges(&self) -> Option<&EdgeIndex> {
        self.gather.as_deref().or(self.sum.as_deref())
    }

    fn out_rows(&self) -> usize {
        self.sum.as_ref().map_or(self.rows, |e| e.num_nodes())
    }
}

/// The kernel's inputs from a [`NormInput`] on a flex device (plain or autodiff): the main
/// tensor (`x`, or `u`), the second (the bias, or `v`) and the spec.
pub(super) fn flex_inputs<T>(
    input: NormInput<'_>,
    params: &NormParams,
    act: Activation,
    sum_into: Option<&GraphBatch>,
    primitive: impl Fn(Tensor<2>) -> T,
) -> (T, Option<T>, Spec) {
    let (a, b, rows, channels, gather, bias) = match input {
        NormInput::Dense { x, bias } => {
            let [rows, channels] = x.dims();
            let b = bias.map(|b| primitive(b.unsqueeze_dim(0)));
            let has = b.is_some();
            (primitive(x), b, rows, channels, None, has)
        }
        NormInput::Edges { u, v, batch } => {
            let channels = u.dims()[1];
            let edges = Arc::clone(&batch.edges);
            let rows = edges.num_edges();
            (
                primitive(u),
                Some(primitive(v)),
                rows,
                channels,
                Some(edges),
                false,
            )
        }
    };
    let sum = sum_into.map(|b| Arc::clone(&b.edges));
    let spec = Spec::new(params, act, [rows, channels], (gather, sum), bias);
    (a, b, spec)
}

impl Spec {
    /// The spec of `[rows, channels]` rows normalised with `params` — gathered from node
    /// tensors along `gather`, summed into the nodes along `sum` — with the parameters on
    /// the host.
    pub(super) fn new(
        params: &NormParams,
        act: Activation,
        [rows, channels]: [usize; 2],
        (gather, sum): (Option<Arc<EdgeIndex>>, Option<Arc<EdgeIndex>>),
        bias: bool,
    ) -> Spec {
        let host_vec = |t: &Tensor<1>| {
            let data = t.clone().into_data().convert::<f32>();
            data.try_to_vec::<f32>().expect("f32 parameters")
        };
        let spec = Spec {
            rows,
            channels,
            field_dim: params.field_dim,
            epsilon: params.epsilon,
            act,
            gather,
            sum,
            bias,
            gamma: host_vec(&params.gamma),
            beta: host_vec(&params.beta),
            running: params
                .running
                .as_ref()
                .map(|(m, v)| (host_vec(m), host_vec(v))),
        };
        assert_eq!(spec.channels % spec.field_dim, 0, "whole fields");
        if let Some(e) = &spec.sum {
            assert_eq!(
                e.num_edges(),
                spec.rows,
                "summed rows are the batch's edges"
            );
        }
        spec
    }
}

/// The normalisation actually applied, per channel: `z = x · scale + shift`.
#[derive(Debug)]
pub(super) struct Norm {
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    scale: Vec<f32>,
    shift: Vec<f32>,
    /// Per field, when computed from the batch.
    batch: Option<(Vec<f32>, Vec<f32>)>,
}

impl Norm {
    pub(super) fn batch_stats(
        &self,
        device: &burn::tensor::Device,
    ) -> Option<(Tensor<1>, Tensor<1>)> {
        self.batch.as_ref().map(|(m, v)| {
            let t = |x: &Vec<f32>| Tensor::from_data(TensorData::new(x.clone(), [x.len()]), device);
            (t(m), t(v))
        })
    }
}

/// One row of the normalisation's input.
#[derive(Clone, Copy)]
enum Rows<'a> {
    Dense {
        x: &'a [f32],
        bias: Option<&'a [f32]>,
    },
    Edges {
        u: &'a [f32],
        v: &'a [f32],
        edges: &'a EdgeIndex,
    },
}

impl Rows<'_> {
    #[inline]
    fn fill(&self, r: usize, out: &mut [f32]) {
        let c = out.len();
        match *self {
            Rows::Dense { x, bias } => {
                let x = &x[r * c..(r + 1) * c];
                match bias {
                    Some(b) => row::add(out, x, b),
                    None => out.copy_from_slice(x),
                }
            }
            Rows::Edges { u, v, edges } => {
                let (i, j) = (edges.dst[r] as usize, edges.src[r] as usize);
                row::add(out, &u[i * c..(i + 1) * c], &v[j * c..(j + 1) * c]);
            }
        }
    }

    /// Asks the CPU to start loading the `c`-wide source row (`v[src]`) that the edge row
    /// [`PREFETCH_EDGES`] after `r` gathers (a no-op for dense rows, past the last edge and
    /// off x86-64): on a large graph the sources' rows are far apart in memory, and gathering
    /// them one by one waits on memory for each. The destination's row `u[dst]` is not asked
    /// for: edges come in the order of their destinations, so those rows are read in order
    /// (the hardware's own prefetcher follows them) and one node's edges share one.
    #[inline]
    fn prefetch_ahead(&self, r: usize, c: usize) {
        let r = r + PREFETCH_EDGES;
        #[cfg(target_arch = "x86_64")]
        if let Rows::Edges { v, edges, .. } = *self
            && r < edges.num_edges()
        {
            use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
            let j = edges.src[r] as usize;
            // One request per 64-byte line of the row.
            for line in v[j * c..(j + 1) * c].chunks(16) {
                // SAFETY: a prefetch reads nothing architecturally; the address is in
                // the slice.
                unsafe { _mm_prefetch::<_MM_HINT_T0>(line.as_ptr().cast()) };
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (r, c);
    }

    /// `out = act(row r · scale + shift)`, or `out += …` with `sum` (`buf`: room for one
    /// row): as [`Rows::fill`] then the activation, with a row that is a sum (an edge's
    /// `u[dst] + v[src]`, a dense row plus its bias) formed and activated in one pass instead
    /// of stored first — the same operations, so the same bits.
    #[inline]
    fn apply<A: Pointwise>(
        &self,
        r: usize,
        out: &mut [f32],
        buf: &mut [f32],
        (scale, shift): (&[f32], &[f32]),
        sum: bool,
    ) {
        let c = out.len();
        let terms = match *self {
            Rows::Edges { u, v, edges } => {
                let (i, j) = (edges.dst[r] as usize, edges.src[r] as usize);
                Some((&u[i * c..(i + 1) * c], &v[j * c..(j + 1) * c]))
            }
            Rows::Dense { x, bias } => bias.map(|b| (&x[r * c..(r + 1) * c], b)),
        };
        match terms {
            Some((a, b)) if sum => row::add_activate::<A, Sum>(out, a, b, scale, shift),
            Some((a, b)) => row::add_activate::<A, Set>(out, a, b, scale, shift),
            None if sum => {
                self.fill(r, buf);
                row::add_activated::<A>(out, buf, scale, shift);
            }
            None => {
                self.fill(r, out);
                row::activate::<A>(out, scale, shift);
            }
        }
    }
}

fn rows_of<'a>(spec: &'a Spec, a: &'a [f32], b: Option<&'a [f32]>) -> Rows<'a> {
    match &spec.gather {
        Some(edges) => Rows::Edges {
            u: a,
            v: b.expect("v"),
            edges,
        },
        None => Rows::Dense { x: a, bias: b },
    }
}

/// The chunks of the sums (statistics, the backward): a function of the sizes only.
fn chunks(spec: &Spec) -> Vec<Chunk> {
    match spec.edges() {
        None => row_chunks(spec.rows),
        Some(e) => edge_chunks(e),
    }
}

/// The chunks of the output pass, which sums nothing across rows (a summed node adds its own
/// edges in their order), so its bits do not depend on them: finer, so that one small
/// graph's rows run on every core.
fn output_chunks(spec: &Spec) -> Vec<Chunk> {
    match spec.edges() {
        None => own_row_chunks(spec.rows),
        Some(e) => own_edge_chunks(e),
    }
}

/// Per-channel sums over all rows, in f64: `add(row, scratch, acc)` adds one row's terms.
/// (Partial sums in f32 over blocks of rows were no faster; with them a fast-against-reference
/// gradient test failed once, possibly from its random draws rather than the precision. A
/// channel with nearly constant input has `1/σ` near `1/√ε`, which magnifies any error of the
/// mean, so f64 it is.)
fn channel_sums<S>(
    chunks: &[Chunk],
    width: usize,
    scratch: impl Fn() -> S + Sync,
    add: impl Fn(usize, &mut S, &mut [f64]) + Sync,
) -> Vec<f64> {
    chunks
        .par_iter()
        .map(|ch| {
            let mut total = vec![0f64; width];
            let mut s = scratch();
            for r in ch.rows.clone() {
                add(r, &mut s, &mut total);
            }
            total
        })
        .collect::<Vec<_>>()
        .into_iter()
        .reduce(add_into)
        .unwrap_or_else(|| vec![0f64; width])
}

/// [`channel_sums`] that also writes one row of `c` values per row, `add(row, scratch, out,
/// acc)`: the same sums in the same chunks and order, and the rows in order (the chunks cover
/// them in order).
fn channel_sums_and_rows<S>(
    chunks: &[Chunk],
    c: usize,
    width: usize,
    scratch: impl Fn() -> S + Sync,
    add: impl Fn(usize, &mut S, &mut [f32], &mut [f64]) + Sync,
) -> (Vec<f32>, Vec<f64>) {
    let (rows, sums) = par_rows(c, chunks.iter().map(|ch| ch.rows.len()), |p, out| {
        let mut total = vec![0f64; width];
        let mut s = scratch();
        for (r, o) in chunks[p].rows.clone().zip(out) {
            add(r, &mut s, o, &mut total);
        }
        total
    });
    let sums = (sums.into_iter().reduce(add_into)).unwrap_or_else(|| vec![0f64; width]);
    (rows, sums)
}

/// Per-channel sums → per-field means over `count` values each.
fn field_means(sums: &[f64], field_dim: usize, count: f64) -> Vec<f64> {
    sums.chunks(field_dim)
        .map(|f| f.iter().sum::<f64>() / count)
        .collect()
}

fn normalisation(spec: &Spec, rows: Rows<'_>, chunks: &[Chunk]) -> Norm {
    let (c, d) = (spec.channels, spec.field_dim);
    let per_channel =
        |per_field: &[f64]| -> Vec<f32> { (0..c).map(|k| per_field[k / d] as f32).collect() };
    let (mean_f, var_f, batch) = match &spec.running {
        Some((m, v)) => (
            m.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            v.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            false,
        ),
        None => {
            let count = (spec.rows * d) as f64;
            let buffer = || vec![0f32; c];
            let sums = channel_sums(chunks, c, buffer, |r, buf, acc| {
                rows.prefetch_ahead(r, c);
                rows.fill(r, buf);
                row::sum_to(acc, buf);
            });
            let mean_f = field_means(&sums, d, count);
            let mean_c = per_channel(&mean_f);
            let sq = channel_sums(chunks, c, buffer, |r, buf, acc| {
                rows.prefetch_ahead(r, c);
                rows.fill(r, buf);
                row::sum_squares_to(acc, buf, &mean_c);
            });
            (mean_f, field_means(&sq, d, count), true)
        }
    };
    let inv_f: Vec<f64> = var_f
        .iter()
        .map(|v| 1.0 / (v + spec.epsilon).sqrt())
        .collect();
    let scale_f: Vec<f64> = inv_f
        .iter()
        .zip(&spec.gamma)
        .map(|(i, &g)| i * g as f64)
        .collect();
    let shift_f: Vec<f64> = (0..mean_f.len())
        .map(|k| spec.beta[k] as f64 - mean_f[k] * scale_f[k])
        .collect();
    let to_f32 = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
    Norm {
        mean: per_channel(&mean_f),
        inv_std: per_channel(&inv_f),
        scale: per_channel(&scale_f),
        shift: per_channel(&shift_f),
        batch: batch.then(|| (to_f32(&mean_f), to_f32(&var_f))),
    }
}

/// The forward kernel: the output (`[rows, C]`, or `[nodes, C]` when summed) and the
/// normalisation used.
pub(super) fn forward(spec: &Spec, a: &[f32], b: Option<&[f32]>) -> (FlexTensor, Norm) {
    match spec.act {
        Activation::Relu => forward_with::<ReluFn>(spec, a, b),
        Activation::Elu => forward_with::<EluFn>(spec, a, b),
    }
}

fn forward_with<A: Pointwise>(spec: &Spec, a: &[f32], b: Option<&[f32]>) -> (FlexTensor, Norm) {
    let rows = rows_of(spec, a, b);
    let chunks = chunks(spec);
    let norm = normalisation(spec, rows, &chunks);
    let out = apply_with::<A>(spec, rows, &output_chunks(spec), &norm);
    (flex_tensor(out, [spec.out_rows(), spec.channels]), norm)
}

/// The forward kernel's output again, `[rows, C]` (or `[nodes, C]` when summed), from the
/// normalisation it used: the same values to the bit (every row alone, a node's edges in
/// their order), for
/// a backward that recomputes the output rather than keeping it.
pub(super) fn recompute(spec: &Spec, a: &[f32], b: Option<&[f32]>, norm: &Norm) -> Vec<f32> {
    let rows = rows_of(spec, a, b);
    let chunks = output_chunks(spec);
    match spec.act {
        Activation::Relu => apply_with::<ReluFn>(spec, rows, &chunks, norm),
        Activation::Elu => apply_with::<EluFn>(spec, rows, &chunks, norm),
    }
}

/// The forward kernel's rows (not summed) times `w: [C, n]` row-major: the product `[rows,
/// n]` and the normalisation used, the same bits as [`forward`] followed by one product.
/// Where the tiles pay ([`tiles_pay`]) and gemm computes each output the same way in a tile
/// ([`same_sums_in_tiles`]), each chunk forms [`TILE_ROWS`] rows and multiplies them while
/// they are in its core's cache, instead of writing the `[rows, C]` block and reading it back.
pub(super) fn forward_product(
    spec: &Spec,
    a: &[f32],
    b: Option<&[f32]>,
    w: &[f32],
) -> (Vec<f32>, Norm) {
    match spec.act {
        Activation::Relu => forward_product_with::<ReluFn>(spec, a, b, w),
        Activation::Elu => forward_product_with::<EluFn>(spec, a, b, w),
    }
}

fn forward_product_with<A: Pointwise>(
    spec: &Spec,
    a: &[f32],
    b: Option<&[f32]>,
    w: &[f32],
) -> (Vec<f32>, Norm) {
    assert!(spec.sum.is_none(), "the rows of an unsummed kernel");
    let c = spec.channels;
    let n = w.len() / c;
    assert_eq!(w.len(), c * n, "w: [{c}, {n}]");
    let rows = rows_of(spec, a, b);
    let norm = normalisation(spec, rows, &chunks(spec));
    let chunks = output_chunks(spec);
    if !(tiles_pay(c, n) && same_sums_in_tiles(c, n)) {
        let h = apply_with::<A>(spec, rows, &chunks, &norm);
        let dims = [spec.rows, c, n];
        return (matmul::product(dims, &h, Read::Plain, w, Read::Plain), norm);
    }
    record_tiles(&chunks, c, n);
    let (scale, shift) = (&norm.scale[..], &norm.shift[..]);
    let (y, _) = par_rows(n, chunks.iter().map(|ch| ch.rows.len()), |p, out| {
        let mut h = vec![0f32; MAX_TILE_ROWS * c];
        for tile in tiles(chunks[p].rows.clone()) {
            let dst = matmul::as_uninit(out.block(tile.len()));
            tile_product::<A>(rows, tile, &mut h, (scale, shift), w, dst);
        }
    });
    (y, norm)
}

/// `act(x · scale + shift)` of every row, or summed into the nodes.
fn apply_with<A: Pointwise>(
    spec: &Spec,
    rows: Rows<'_>,
    chunks: &[Chunk],
    norm: &Norm,
) -> Vec<f32> {
    let c = spec.channels;
    let (scale, shift) = (&norm.scale[..], &norm.shift[..]);
    let (out, _) = match &spec.sum {
        None => par_rows(c, chunks.iter().map(|ch| ch.rows.len()), |p, out| {
            for (r, o) in chunks[p].rows.clone().zip(out) {
                rows.prefetch_ahead(r, c);
                rows.apply::<A>(r, o, &mut [], (scale, shift), false);
            }
        }),
        Some(edges) => par_rows(c, chunks.iter().map(|ch| ch.nodes.len()), |p, out| {
            let plain = matches!(rows, Rows::Dense { bias: None, .. });
            let mut buf = vec![0f32; if plain { c } else { 0 }];
            for (i, o) in chunks[p].nodes.clone().zip(out) {
                for r in edges.offsets[i]..edges.offsets[i + 1] {
                    rows.prefetch_ahead(r, c);
                    rows.apply::<A>(r, o, &mut buf, (scale, shift), true);
                }
            }
        }),
    };
    out
}

/// Edges per tile of [`edge_mlp_summed_running`]: a tile's two row blocks stay in a core's L2
/// cache (2 × 256 KB at the paper's 256 channels).
const TILE_ROWS: usize = 256;

/// The most edge rows of the hidden width [`edge_mlp_summed_running`] holds at once: two
/// blocks of a tile per chunk.
pub(crate) const TILED_ROWS: usize = crate::kernels::parallel::MAX_CHUNKS * 2 * MAX_TILE_ROWS;

/// How many edges ahead [`Rows::prefetch_ahead`] asks for the rows to gather.
const PREFETCH_EDGES: usize = 8;

/// `Σ_{j→i} act(norm₂(act(norm₁(u_i + v_j)) · w + bias))` per node, both normalisations with
/// their running statistics (evaluation): `first` the spec of the edges' kernel, `second` of
/// the dense kernel over the product's rows summed into the nodes, `w: [C₁, C₂]` row-major.
/// The same operations in the same order as [`forward`] of `first`, the product and
/// [`forward`] of `second`, so the same bits (gemm sums each output over the whole `C₁` in
/// one block at these widths; tested against the three passes) — but tile by tile: each
/// chunk of whole nodes forms [`TILE_ROWS`] edges' rows, multiplies them and sums them into
/// its nodes while they are in cache, instead of writing and reading back two
/// `[edges, channels]` blocks (on a 100 000-node graph, 317 MB each at 64 channels).
pub(super) fn edge_mlp_summed_running(
    first: &Spec,
    second: &Spec,
    (u, v): (&[f32], &[f32]),
    w: &[f32],
    bias: Option<&[f32]>,
) -> FlexTensor {
    match first.act {
        Activation::Relu => edge_mlp_summed_running_with::<ReluFn>(first, second, (u, v), w, bias),
        Activation::Elu => edge_mlp_summed_running_with::<EluFn>(first, second, (u, v), w, bias),
    }
}

fn edge_mlp_summed_running_with<A: Pointwise>(
    first: &Spec,
    second: &Spec,
    (u, v): (&[f32], &[f32]),
    w: &[f32],
    bias: Option<&[f32]>,
) -> FlexTensor {
    let edges = first
        .gather
        .as_deref()
        .expect("the first kernel's rows are edges");
    assert!(
        first.running.is_some() && second.running.is_some(),
        "running statistics"
    );
    assert_eq!(first.act, second.act, "one activation");
    let (c, n) = (first.channels, second.channels);
    assert_eq!(w.len(), c * n, "w: [{c}, {n}]");
    let rows = rows_of(first, u, Some(v));
    // With running statistics the normalisations read no rows.
    let norm1 = normalisation(first, rows, &[]);
    let norm2 = normalisation(second, Rows::Dense { x: &[], bias }, &[]);
    let first_norm = (&norm1.scale[..], &norm1.shift[..]);
    let second_norm = (&norm2.scale[..], &norm2.shift[..]);
    let chunks = own_edge_chunks(edges);
    record_tiles(&chunks, c, n);
    let (out, _) = par_rows(n, chunks.iter().map(|ch| ch.nodes.len()), |p, out| {
        let chunk = &chunks[p];
        let mut nodes: Vec<&mut [f32]> = out.collect();
        let mut h = vec![0f32; MAX_TILE_ROWS * c];
        let mut z = Vec::<f32>::with_capacity(MAX_TILE_ROWS * n);
        let mut buf = vec![0f32; if bias.is_none() { n } else { 0 }];
        for tile in tiles(chunk.rows.clone()) {
            z.clear();
            let dst = &mut z.spare_capacity_mut()[..tile.len() * n];
            tile_product::<A>(rows, tile.clone(), &mut h, first_norm, w, dst);
            // SAFETY: `product_into` wrote all `tile.len() · n` elements.
            unsafe { z.set_len(tile.len() * n) };
            let products = Rows::Dense { x: &z, bias };
            for r in tile.clone() {
                let node = &mut nodes[edges.dst[r] as usize - chunk.nodes.start];
                products.apply::<A>(r - tile.start, node, &mut buf, second_norm, true);
            }
        }
    });
    flex_tensor(out, [edges.num_nodes(), n])
}

/// One tile of rows through the kernel into `h` (at least the tile's rows long), then times
/// `w: [C, n]` into `dst` (`[tile, n]`, every element written), on the calling thread.
fn tile_product<A: Pointwise>(
    rows: Rows<'_>,
    tile: Range<usize>,
    h: &mut [f32],
    norm: (&[f32], &[f32]),
    w: &[f32],
    dst: &mut [MaybeUninit<f32>],
) {
    let c = norm.0.len();
    let h = &mut h[..tile.len() * c];
    for (r, row) in tile.clone().zip(h.chunks_exact_mut(c)) {
        rows.prefetch_ahead(r, c);
        rows.apply::<A>(r, row, &mut [], norm, false);
    }
    let dims = [tile.len(), c, w.len() / c];
    matmul::product_into(dims, h, Read::Plain, w, Read::Plain, dst, false);
}

/// Whether [`edge_mlp_summed_running`] and [`forward_product`] tile a product by `[c, n]`:
/// gemm packs the weight again for every tile, which costs little while the weight stays in
/// a core's L2 cache (≤ 256 KB: MP-VIN's `256 × 256` at the paper preset). Wider weights keep
/// the three passes (measured once with the tiles applied to every product of evaluation:
/// Sym-MP-VIN's dense weights, up to `1 040 × 1 040`, then planned a 100 000-node graph in
/// 7.3–8.1 s against 6.6–7.9 s untiled).
pub(crate) fn tiles_pay(c: usize, n: usize) -> bool {
    c.saturating_mul(n) <= TILE_ROWS * TILE_ROWS
}

/// `rows` in tiles of [`TILE_ROWS`], the last one partial, or one row longer where a single
/// row would be left over: gemm multiplies a lone row by another method (a matrix-vector
/// product, its sums in another order), so a tile of one row would not give the bits of the
/// same row in a larger product.
fn tiles(rows: Range<usize>) -> impl Iterator<Item = Range<usize>> {
    let end = rows.end;
    let stop = if rows.len() > TILE_ROWS && rows.len() % TILE_ROWS == 1 {
        end - 1
    } else {
        end
    };
    (rows.start..stop).step_by(TILE_ROWS).map(move |t| {
        t..if t + TILE_ROWS >= stop {
            end
        } else {
            t + TILE_ROWS
        }
    })
}

/// The largest tile [`tiles`] makes.
const MAX_TILE_ROWS: usize = TILE_ROWS + 1;

/// Whether gemm computes every output of a product `[m, k] · [k, n]` (both read plainly) by
/// the same method, its sum in one block in the same order, whatever `m` is beyond one row:
/// it blocks the sum only beyond 512 terms, and it takes a matrix-vector product for one
/// column — but another method for one column of at most 256 rows.
fn same_sums_in_tiles(k: usize, n: usize) -> bool {
    k <= 512 && n > 1
}

/// Records, for `e2plan bench`'s floor, the products of the tiles of `chunks` (`[tile, c] ·
/// [c, n]`), as they will run on the pool's threads.
fn record_tiles(chunks: &[Chunk], c: usize, n: usize) {
    for t in chunks.iter().flat_map(|ch| tiles(ch.rows.clone())) {
        matmul::record_product(Product {
            dims: [t.len(), c, n],
            lhs_transposed: false,
            rhs_transposed: false,
            spread: true,
        });
    }
}

/// The gradients of the kernel's inputs: of `a` (x or u), of `b` (bias or v), γ and β.
pub(super) struct Grads {
    pub(super) a: Vec<f32>,
    pub(super) b: Option<Vec<f32>>,
    pub(super) gamma: Vec<f32>,
    pub(super) beta: Vec<f32>,
}

/// The kernel's backward from the upstream gradient `grad` of its output.
pub(super) fn backward(
    spec: &Spec,
    a: &[f32],
    b: Option<&[f32]>,
    norm: &Norm,
    grad: &[f32],
) -> Grads {
    match spec.act {
        Activation::Relu => backward_with::<ReluFn>(spec, a, b, norm, grad, None),
        Activation::Elu => backward_with::<EluFn>(spec, a, b, norm, grad, None),
    }
}

/// Where [`backward_with_output`] hands the output rows `[rows, C]`.
pub(super) type OutputRows<'a> = &'a mut dyn FnMut(&[f32]);

/// [`backward`], handing `output` the forward's output rows `[rows, C]` (not summed) as
/// [`recompute`] gives them, to the bit, formed in the backward's first pass over the rows
/// instead of in a pass of their own; they are dropped when `output` returns, before the
/// input's gradient is formed.
pub(super) fn backward_with_output(
    spec: &Spec,
    a: &[f32],
    b: Option<&[f32]>,
    norm: &Norm,
    grad: &[f32],
    output: OutputRows<'_>,
) -> Grads {
    assert!(spec.sum.is_none(), "the output rows of an unsummed kernel");
    match spec.act {
        Activation::Relu => backward_with::<ReluFn>(spec, a, b, norm, grad, Some(output)),
        Activation::Elu => backward_with::<EluFn>(spec, a, b, norm, grad, Some(output)),
    }
}

fn backward_with<A: Pointwise>(
    spec: &Spec,
    a: &[f32],
    b: Option<&[f32]>,
    norm: &Norm,
    grad: &[f32],
    output: Option<OutputRows<'_>>,
) -> Grads {
    let rows = rows_of(spec, a, b);
    let chunks = chunks(spec);
    let (c, d) = (spec.channels, spec.field_dim);
    // The upstream gradient of row r: its own row, or its destination node's when summed.
    let grad_row = |r: usize| -> &[f32] {
        let i = spec.sum.as_ref().map_or(r, |e| e.dst[r] as usize);
        &grad[i * c..(i + 1) * c]
    };
    // dz and x̂ of row r into the buffers (x in `dz` on entry is overwritten).
    let constants = Constants {
        mean: &norm.mean,
        inv_std: &norm.inv_std,
        scale: &norm.scale,
        shift: &norm.shift,
    };
    let scale = &norm.scale[..];
    let local = |r: usize, dz: &mut [f32], xhat: &mut [f32]| {
        rows.prefetch_ahead(r, c);
        rows.fill(r, dz);
        row::local_gradient::<A>(dz, xhat, grad_row(r), constants);
    };
    let sums = match output {
        None => {
            let buffers = || (vec![0f32; c], vec![0f32; c]);
            channel_sums(&chunks, 2 * c, buffers, |r, (dz, xhat), acc| {
                local(r, dz, xhat);
                let (s1, s2) = acc.split_at_mut(c);
                row::sum_moments_to(s1, s2, dz, xhat);
            })
        }
        Some(output) => {
            // The same sums, each row's output written beside them.
            let buffers = || (vec![0f32; c], vec![0f32; c]);
            let (out, sums) =
                channel_sums_and_rows(&chunks, c, 2 * c, buffers, |r, (dz, xhat), h, acc| {
                    rows.prefetch_ahead(r, c);
                    rows.fill(r, dz);
                    row::local_gradient_output::<A>(dz, xhat, h, grad_row(r), constants);
                    let (s1, s2) = acc.split_at_mut(c);
                    row::sum_moments_to(s1, s2, dz, xhat);
                });
            output(&out);
            sums
        }
    };
    let d_beta = field_means(&sums[..c], d, 1.0);
    let d_gamma = field_means(&sums[c..], d, 1.0);
    let count = (spec.rows * d) as f32;
    let batch = spec.running.is_none();
    let (mean_dz, mean_dzx): (Vec<f32>, Vec<f32>) = (0..c)
        .map(|k| {
            if batch {
                (
                    (d_beta[k / d] as f32) / count,
                    (d_gamma[k / d] as f32) / count,
                )
            } else {
                (0.0, 0.0)
            }
        })
        .unzip();
    // dx of row r into `dz`.
    let dx = |r: usize, dz: &mut [f32], xhat: &mut [f32]| {
        local(r, dz, xhat);
        row::input_gradient(dz, xhat, scale, &mean_dz, &mean_dzx);
    };
    let to_f32 = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<_>>();
    let (ga, gb) = match &spec.gather {
        None => {
            let buffer = || vec![0f32; c];
            let (gx, bias_sums) =
                channel_sums_and_rows(&chunks, c, c, buffer, |r, xhat, o, acc| {
                    dx(r, o, xhat);
                    row::sum_to(acc, o);
                });
            (gx, spec.bias.then(|| to_f32(bias_sums)))
        }
        Some(edges) => {
            let n = edges.num_nodes();
            let (gu, gv) = par_rows(c, chunks.iter().map(|ch| ch.nodes.len()), |p, out| {
                // The chunk's own rows of `v`'s gradient, summed in chunk order below.
                let mut gv = NodeRows::for_sources(edges, &chunks[p], c);
                let (mut buf, mut xhat) = (vec![0f32; c], vec![0f32; c]);
                for (i, o) in chunks[p].nodes.clone().zip(out) {
                    for r in edges.offsets[i]..edges.offsets[i + 1] {
                        dx(r, &mut buf, &mut xhat);
                        row::add_to(o, &buf);
                        row::add_to(gv.row(edges.src[r] as usize), &buf);
                    }
                }
                gv
            });
            (gu, Some(sum_node_rows(n, c, &gv)))
        }
    };
    Grads {
        a: ga,
        b: gb,
        gamma: to_f32(d_gamma),
        beta: to_f32(d_beta),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The output pass may cut the rows anywhere (finer than the sums do): each row, and each
    /// node's sum over its edges in their order, is computed alone.
    #[test]
    fn the_output_pass_gives_the_same_bits_however_the_rows_are_cut() {
        let (n, c, per_node) = (300, 20, 5);
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        for i in 0..n {
            for k in 0..per_node {
                dst.push(i as i64);
                src.push(((i * 7 + k * 13) % n) as i64);
            }
        }
        let edges = Arc::new(EdgeIndex::new(n, &src, &dst));
        let u: Vec<f32> = (0..n * c).map(|i| (i as f32 * 0.37).sin()).collect();
        let v: Vec<f32> = (0..n * c).map(|i| (i as f32 * 0.11).cos()).collect();
        for summed in [false, true] {
            let spec = Spec {
                rows: n * per_node,
                channels: c,
                field_dim: 1,
                epsilon: 1e-5,
                act: Activation::Elu,
                gather: Some(Arc::clone(&edges)),
                sum: summed.then(|| Arc::clone(&edges)),
                bias: false,
                gamma: vec![1.5; c],
                beta: vec![0.1; c],
                running: None,
            };
            let rows = rows_of(&spec, &u, Some(&v));
            let norm = normalisation(&spec, rows, &chunks(&spec));
            let fine = output_chunks(&spec);
            assert!(fine.len() > 1, "{} output chunks", fine.len());
            let whole = [Chunk {
                rows: 0..spec.rows,
                nodes: 0..n,
            }];
            let bits = |chunks: &[Chunk]| {
                let out = apply_with::<EluFn>(&spec, rows, chunks, &norm);
                out.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            };
            assert_eq!(bits(&fine), bits(&whole), "summed: {summed}");
        }
    }

    /// The tiles cover the rows in order, none longer than [`MAX_TILE_ROWS`], and none of one
    /// row unless the rows are one.
    #[test]
    fn tiles_cover_the_rows_and_leave_no_row_alone() {
        for len in [0, 1, 2, 255, 256, 257, 258, 512, 513, 514, 1000, 1025] {
            let rows = 7..7 + len;
            let tiles: Vec<_> = tiles(rows.clone()).collect();
            let covered: Vec<usize> = tiles.iter().flat_map(|t| t.clone()).collect();
            assert_eq!(covered, rows.clone().collect::<Vec<_>>(), "{len} rows");
            for t in &tiles {
                assert!(
                    t.len() <= MAX_TILE_ROWS,
                    "{len} rows: a tile of {}",
                    t.len()
                );
                assert!(t.len() > 1 || len == 1, "{len} rows: a tile of one row");
            }
        }
    }

    /// The kernel's rows multiplied tile by tile give the bits of the whole `[rows, C]` block
    /// multiplied at once, whatever the chunks' lengths leave in their last tiles (here 0, 1
    /// and 2 rows beyond whole tiles), at a narrow width and at the paper's 256 channels; a
    /// width whose sums gemm blocks, and a single output column, take the two passes.
    #[test]
    fn the_product_in_tiles_gives_the_bits_of_one_product() {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for (c, n, rows) in [
            (24, 40, 1),
            (24, 40, 300),
            (24, 40, 8 * 256),
            (24, 40, 8 * 257),
            (24, 40, 8 * 258),
            (24, 40, 8 * 513),
            (24, 2, 8 * 256),
            (24, 1, 8 * 256),
            (24, 1, 8 * 257),
            (256, 256, 8 * 257),
            (600, 8, 700),
        ] {
            let x: Vec<f32> = (0..rows * c)
                .map(|i| (i as f32 * 0.37).sin() * 2.0)
                .collect();
            let bias: Vec<f32> = (0..c).map(|i| (i as f32 * 0.9).cos()).collect();
            let w: Vec<f32> = (0..c * n).map(|i| (i as f32 * 0.13).sin() * 0.1).collect();
            for act in [Activation::Relu, Activation::Elu] {
                let spec = Spec {
                    rows,
                    channels: c,
                    field_dim: 1,
                    epsilon: 1e-5,
                    act,
                    gather: None,
                    sum: None,
                    bias: true,
                    gamma: vec![1.5; c],
                    beta: vec![0.1; c],
                    running: None,
                };
                let (h, norm) = forward(&spec, &x, Some(&bias));
                let want = matmul::product(
                    [rows, c, n],
                    crate::kernels::dispatch::values(&h),
                    Read::Plain,
                    &w,
                    Read::Plain,
                );
                let (got, tiled_norm) = forward_product(&spec, &x, Some(&bias), &w);
                let what = format!("{act:?}, [{rows}, {c}] · [{c}, {n}]");
                assert_eq!(bits(&got), bits(&want), "{what}");
                assert_eq!(bits(&tiled_norm.scale), bits(&norm.scale), "{what}");
                assert_eq!(bits(&tiled_norm.shift), bits(&norm.shift), "{what}");
            }
        }
    }
}
