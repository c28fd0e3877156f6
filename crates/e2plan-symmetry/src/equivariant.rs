//! Field types and the bases of equivariant linear maps between them.
//!
//! A linear map `W: R^{d_in} → R^{d_out}` is `G`-equivariant when
//!
//! ```text
//! W ρ_in(g) = ρ_out(g) W     for every g ∈ G (equivalently, for the generators)
//! ```
//!
//! The solutions form a vector space `Hom_G(ρ_in, ρ_out)`. Between direct sums it splits
//! into blocks, one per pair of summands, so [`hom_basis`] solves the constraint once per
//! pair of *representations* (null space of the stacked constraint, by SVD), caches it, and
//! [`FieldBasis`] places the cached blocks for a pair of *field types*.
//! For regular → regular the space is spanned by group convolutions `W[g, h] = w(g⁻¹h)`,
//! whose weight-sharing pattern [`regular_convolution_indices`] returns.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use nalgebra::DMatrix;

use crate::SymmetryError;
use crate::group::{Element, Group};
use crate::representation::Representation;

/// A field type: a list of representations of one group, stacked into one feature vector
/// (escnn's `FieldType`). Channel `c` of the vector belongs to the field whose offset range
/// contains `c`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FieldType {
    group: Group,
    fields: Vec<Representation>,
}

impl FieldType {
    /// A field type from its fields.
    ///
    /// # Errors
    /// [`SymmetryError::GroupMismatch`] when a field is of another group.
    pub fn new(group: Group, fields: Vec<Representation>) -> Result<Self, SymmetryError> {
        for f in &fields {
            if f.group() != group {
                return Err(SymmetryError::GroupMismatch {
                    expected: group,
                    found: f.group(),
                });
            }
        }
        Ok(Self { group, fields })
    }

    /// `n` copies of one representation.
    pub fn repeated(rep: &Representation, n: usize) -> Self {
        Self {
            group: rep.group(),
            fields: vec![rep.clone(); n],
        }
    }

    /// The concatenation of two field types of the same group.
    ///
    /// # Errors
    /// [`SymmetryError::GroupMismatch`] when the groups differ.
    pub fn concat(&self, other: &FieldType) -> Result<Self, SymmetryError> {
        let mut fields = self.fields.clone();
        fields.extend(other.fields.iter().cloned());
        Self::new(self.group, fields)
    }

    /// The group.
    pub fn group(&self) -> Group {
        self.group
    }

    /// The fields, in channel order.
    pub fn fields(&self) -> &[Representation] {
        &self.fields
    }

    /// Total number of channels.
    pub fn dim(&self) -> usize {
        self.fields.iter().map(Representation::dim).sum()
    }

    /// The first channel of each field.
    pub fn offsets(&self) -> Vec<usize> {
        let mut acc = 0;
        self.fields
            .iter()
            .map(|f| {
                let o = acc;
                acc += f.dim();
                o
            })
            .collect()
    }

    /// The whole type as one representation (the direct sum of its fields).
    ///
    /// # Errors
    /// [`SymmetryError::InvalidRepresentation`] for an empty field type.
    pub fn representation(&self) -> Result<Representation, SymmetryError> {
        Representation::direct_sum(&self.fields)
    }

    /// The fields grouped into runs of consecutive copies of one representation, in channel
    /// order (`[trivial, trivial, standard]` is `2×trivial, 1×standard`): the blocks by which
    /// equivariant layers assemble their weights.
    pub fn runs(&self) -> Vec<FieldRun> {
        let mut out: Vec<FieldRun> = Vec::new();
        for f in &self.fields {
            match out.last_mut() {
                Some(r) if &r.rep == f => r.count += 1,
                _ => out.push(FieldRun {
                    rep: f.clone(),
                    count: 1,
                }),
            }
        }
        out
    }

    /// `ρ(g)` for the whole type, block-diagonal.
    pub fn matrix(&self, g: crate::Element) -> DMatrix<f64> {
        let d = self.dim();
        let mut m = DMatrix::zeros(d, d);
        let mut o = 0;
        for f in &self.fields {
            m.view_mut((o, o), (f.dim(), f.dim()))
                .copy_from(f.matrix(g));
            o += f.dim();
        }
        m
    }
}

/// `[2×trivial + 1×standard] of D8`: the runs of a field type and its group.
impl std::fmt::Display for FieldType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let parts: Vec<String> = self
            .runs()
            .iter()
            .map(|r| format!("{}×{}", r.count, r.rep.name()))
            .collect();
        write!(f, "[{}] of {}", parts.join(" + "), self.group)
    }
}

/// Consecutive fields of one representation within a [`FieldType`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FieldRun {
    /// The representation of each field.
    pub rep: Representation,
    /// How many consecutive copies.
    pub count: usize,
}

impl FieldRun {
    /// Channels of the run: `count · dim ρ`.
    pub fn channels(&self) -> usize {
        self.count * self.rep.dim()
    }
}

/// An orthonormal (Frobenius) basis of `Hom_G(ρ_in, ρ_out)`; each matrix is `d_out × d_in`.
pub type Basis = Arc<Vec<DMatrix<f64>>>;

type CacheKey = (Group, String, String);

fn cache() -> &'static Mutex<HashMap<CacheKey, Basis>> {
    static CACHE: OnceLock<Mutex<HashMap<CacheKey, Basis>>> = OnceLock::new();
    CACHE.get_or_init(|| Mutex::new(HashMap::new()))
}

/// The basis of equivariant maps `ρ_in → ρ_out`, solved once per pair and cached.
///
/// # Errors
/// [`SymmetryError::GroupMismatch`] when the two representations are of different groups.
pub fn hom_basis(
    rep_in: &Representation,
    rep_out: &Representation,
) -> Result<Basis, SymmetryError> {
    if rep_in.group() != rep_out.group() {
        return Err(SymmetryError::GroupMismatch {
            expected: rep_in.group(),
            found: rep_out.group(),
        });
    }
    let key = (
        rep_in.group(),
        rep_in.name().to_owned(),
        rep_out.name().to_owned(),
    );
    if let Some(b) = cache().lock().expect("cache poisoned").get(&key) {
        return Ok(b.clone());
    }
    let basis = Arc::new(solve_hom(rep_in, rep_out));
    cache()
        .lock()
        .expect("cache poisoned")
        .insert(key, basis.clone());
    Ok(basis)
}

/// Solves `W ρ_in(g) = ρ_out(g) W` for the group's generators, uncached.
///
/// The unknown `W` (`d_out × d_in`, row-major) is stacked into a vector; each generator adds
/// `d_out·d_in` linear constraints; the basis is the right null space of the stacked
/// constraint matrix (singular values below `1e-9 · max(1, σ_max)`), orthonormal in the
/// Frobenius inner product.
pub fn solve_hom(rep_in: &Representation, rep_out: &Representation) -> Vec<DMatrix<f64>> {
    let gens = rep_in.group().generators();
    commutant(
        gens.iter().map(|&g| (rep_in.matrix(g), rep_out.matrix(g))),
        rep_in.dim(),
        rep_out.dim(),
    )
}

/// The `d_out × d_in` matrices `W` with `ρ_out W = W ρ_in` for every given pair `(ρ_in, ρ_out)`:
/// the right null space of the stacked constraints (singular values below
/// `1e-9 · max(1, σ_max)`), orthonormal in the Frobenius inner product.
fn commutant<'a>(
    pairs: impl ExactSizeIterator<Item = (&'a DMatrix<f64>, &'a DMatrix<f64>)>,
    di: usize,
    d_o: usize,
) -> Vec<DMatrix<f64>> {
    let unknowns = di * d_o;
    // Always at least `unknowns` rows so the SVD returns a full set of right vectors.
    let rows = unknowns * pairs.len().max(1);
    let mut c = DMatrix::<f64>::zeros(rows, unknowns);
    for (gi, (ri, ro)) in pairs.enumerate() {
        for a in 0..d_o {
            for b in 0..di {
                let row = gi * unknowns + a * di + b;
                // (ρ_out W)[a,b] = Σ_c ρ_out[a,c] W[c,b]
                for cc in 0..d_o {
                    c[(row, cc * di + b)] += ro[(a, cc)];
                }
                // (W ρ_in)[a,b] = Σ_c W[a,c] ρ_in[c,b]
                for cc in 0..di {
                    c[(row, a * di + cc)] -= ri[(cc, b)];
                }
            }
        }
    }
    let svd = c.svd(false, true);
    let v_t = svd.v_t.expect("requested V^T");
    let sigma_max = svd.singular_values.max().max(1.0);
    let mut basis = Vec::new();
    for (i, &s) in svd.singular_values.iter().enumerate() {
        if s < 1e-9 * sigma_max {
            let v = v_t.row(i);
            let mut m = DMatrix::from_row_slice(d_o, di, v.transpose().as_slice());
            clean(&mut m);
            basis.push(m);
        }
    }
    basis
}

/// Rounds entries within 1e-12 of zero to zero, so exact structure survives the SVD.
fn clean(m: &mut DMatrix<f64>) {
    for x in m.iter_mut() {
        if x.abs() < 1e-12 {
            *x = 0.0;
        }
    }
}

/// One block of a [`FieldBasis`]: the basis of maps from the input field at `in_offset` to
/// the output field at `out_offset`.
#[derive(Clone, Debug)]
pub struct BasisBlock {
    /// First output channel of the block.
    pub out_offset: usize,
    /// First input channel of the block.
    pub in_offset: usize,
    /// Basis matrices (`out field dim × in field dim`).
    pub basis: Basis,
}

/// The basis of equivariant linear maps between two field types, as blocks.
///
/// A weight is `W = Σ_b Σ_i c_{b,i} · place(block_b, basis_{b,i})`; the coefficient vector
/// has [`FieldBasis::dim`] entries, ordered block by block.
#[derive(Clone, Debug)]
pub struct FieldBasis {
    in_dim: usize,
    out_dim: usize,
    blocks: Vec<BasisBlock>,
}

impl FieldBasis {
    /// The basis of `Hom_G(in_type, out_type)`.
    ///
    /// # Errors
    /// [`SymmetryError::GroupMismatch`] when the two types are of different groups.
    pub fn new(in_type: &FieldType, out_type: &FieldType) -> Result<Self, SymmetryError> {
        if in_type.group() != out_type.group() {
            return Err(SymmetryError::GroupMismatch {
                expected: in_type.group(),
                found: out_type.group(),
            });
        }
        let mut blocks = Vec::new();
        for (fo, oo) in out_type.fields().iter().zip(out_type.offsets()) {
            for (fi, io) in in_type.fields().iter().zip(in_type.offsets()) {
                let basis = hom_basis(fi, fo)?;
                if !basis.is_empty() {
                    blocks.push(BasisBlock {
                        out_offset: oo,
                        in_offset: io,
                        basis,
                    });
                }
            }
        }
        Ok(Self {
            in_dim: in_type.dim(),
            out_dim: out_type.dim(),
            blocks,
        })
    }

    /// Number of free coefficients (the dimension of `Hom_G`).
    pub fn dim(&self) -> usize {
        self.blocks.iter().map(|b| b.basis.len()).sum()
    }

    /// The blocks, in coefficient order.
    pub fn blocks(&self) -> &[BasisBlock] {
        &self.blocks
    }

    /// Input and output channel counts.
    pub fn shape(&self) -> (usize, usize) {
        (self.out_dim, self.in_dim)
    }

    /// The dense weight `Σ c_i B_i` (`out_dim × in_dim`).
    ///
    /// # Errors
    /// [`SymmetryError::InvalidRepresentation`] when `coefficients.len() != self.dim()`.
    pub fn dense(&self, coefficients: &[f64]) -> Result<DMatrix<f64>, SymmetryError> {
        if coefficients.len() != self.dim() {
            return Err(SymmetryError::InvalidRepresentation(format!(
                "expected {} basis coefficients, found {}",
                self.dim(),
                coefficients.len()
            )));
        }
        let mut w = DMatrix::zeros(self.out_dim, self.in_dim);
        let mut c = coefficients.iter();
        for block in &self.blocks {
            for b in block.basis.iter() {
                let coef = *c.next().expect("length checked");
                let mut view = w.view_mut((block.out_offset, block.in_offset), b.shape());
                view += b * coef;
            }
        }
        Ok(w)
    }
}

/// Weight-sharing indices of a regular → regular group convolution: entry `g·|G| + h` is the
/// index of `g⁻¹h`, so `W[g, h] = w[idx[g·|G| + h]]` for a parameter vector `w ∈ R^|G|`.
/// These `|G|` matrices span `Hom_G(regular, regular)`; one gather builds the weight.
pub fn regular_convolution_indices(group: Group) -> Vec<usize> {
    let n = group.order();
    let mut idx = Vec::with_capacity(n * n);
    for g in group.elements() {
        let gi = group.inverse(g);
        for h in group.elements() {
            idx.push(group.index(group.compose(gi, h)));
        }
    }
    idx
}

/// Where `g` moves a kernel offset `x = (Δrow, Δcol)` of the pixel grid.
///
/// An element that maps the grid onto itself — every element of a group of rotation order 1,
/// 2 or 4, and for rotation order 8 the even rotations and their reflections — moves `x` as it
/// moves the plane (`docs/conventions.md`), exactly. A 45° rotation has no image on the grid; for rotation
/// order 8 the rotation `r` moves `x` one eighth of the way round its square ring (the `8ρ`
/// offsets with `max(|Δrow|, |Δcol|) = ρ`, shifted by `ρ` cells counter-clockwise), the ring
/// permutation behind approximately 45°-equivariant grid kernels. Either way this is an action
/// of the group (`grid_offset(ab, x) = grid_offset(a, grid_offset(b, x))`, tested), and on
/// `r²` (90°) the ring shift is the exact rotation.
///
/// # Errors
/// [`SymmetryError::InvalidRepresentation`] for a rotation order other than 1, 2, 4 or 8.
pub fn grid_offset(group: Group, g: Element, x: [i64; 2]) -> Result<[i64; 2], SymmetryError> {
    let n = group.rotation_order();
    if 4usize.is_multiple_of(n) {
        let q = group.act(g, [x[0] as f64, x[1] as f64]);
        return Ok([q[0].round() as i64, q[1].round() as i64]);
    }
    if n != 8 {
        return Err(SymmetryError::InvalidRepresentation(format!(
            "grid kernels need a group of rotation order 1, 2, 4 or 8 (the square grid has \
             no image of a {}° rotation), found {group}",
            360 / n
        )));
    }
    // `r^k f` is `R^k F` with `F = diag(1, −1)`: flip first, then k eighth-turns of the ring.
    let x = if g.flip { [x[0], -x[1]] } else { x };
    let rho = x[0].abs().max(x[1].abs());
    if rho == 0 {
        return Ok(x);
    }
    let ring = square_ring(rho);
    let t = ring
        .iter()
        .position(|&c| c == x)
        .expect("every offset lies on its ring");
    Ok(ring[(t + g.rotation * rho as usize) % ring.len()])
}

/// The `8ρ` offsets with `max(|a|, |b|) = ρ ≥ 1`, counter-clockwise (from the first axis towards
/// the second, as the rotation matrices turn) starting at `(ρ, 0)`.
fn square_ring(rho: i64) -> Vec<[i64; 2]> {
    let mut ring = Vec::with_capacity(8 * rho as usize);
    let mut at = [rho, 0];
    for (step, count) in [
        ([0, 1], rho),
        ([-1, 0], 2 * rho),
        ([0, -1], 2 * rho),
        ([1, 0], 2 * rho),
        ([0, 1], rho),
    ] {
        for _ in 0..count {
            ring.push(at);
            at = [at[0] + step[0], at[1] + step[1]];
        }
    }
    ring
}

/// The basis of `size × size` steerable convolution kernels from `ρ_in` to `ρ_out` on the
/// pixel grid: `K(g·x) = ρ_out(g) K(x) ρ_in(g)⁻¹` for every offset `x = (Δrow, Δcol)` and every
/// `g`, with `g` acting on offsets by [`grid_offset`]: as on positions (`docs/conventions.md`) for the
/// groups whose rotations map the grid onto itself (rotation order 1, 2 or 4), where the
/// convolution is exactly equivariant; for rotation order 8 (C8, D8) the 45° rotation turns
/// each square ring of offsets by an eighth, so the convolution is exactly equivariant under
/// the 90° subgroup and only approximately under 45° (a grid map has no exact 45° rotation).
///
/// Each basis kernel is row-major `[d_out, d_in, size, size]`, orthonormal (Frobenius).
///
/// # Errors
/// [`SymmetryError::GroupMismatch`] for representations of different groups;
/// [`SymmetryError::InvalidRepresentation`] for an even size or a rotation order other than
/// 1, 2, 4 or 8.
pub fn conv_basis(
    rep_in: &Representation,
    rep_out: &Representation,
    size: usize,
) -> Result<Vec<Vec<f64>>, SymmetryError> {
    let group = rep_in.group();
    if rep_out.group() != group {
        return Err(SymmetryError::GroupMismatch {
            expected: group,
            found: rep_out.group(),
        });
    }
    if size.is_multiple_of(2) {
        return Err(SymmetryError::InvalidRepresentation(format!(
            "grid convolutions need an odd kernel size, found {size}×{size}"
        )));
    }
    grid_offset(group, group.identity(), [0, 0])?;
    let (di, d_o) = (rep_in.dim(), rep_out.dim());
    let cells = size * size;
    let half = (size / 2) as i64;
    let index = |x: [i64; 2]| ((x[0] + half) as usize) * size + (x[1] + half) as usize;
    let elements: Vec<Element> = group.elements().collect();
    // Solved orbit by orbit of the offsets: on the orbit of `x₀` a kernel is fixed by
    // `K(x₀)`, any map that commutes with the stabiliser of `x₀`, through
    // `K(g·x₀) = ρ_out(g) K(x₀) ρ_in(g)⁻¹` — small systems instead of one over every offset.
    let mut seen = vec![false; cells];
    let mut basis = Vec::new();
    for r in -half..=half {
        for c in -half..=half {
            let x0 = [r, c];
            if seen[index(x0)] {
                continue;
            }
            // Each orbit point with one element that takes x₀ there, and the stabiliser.
            let mut orbit = Vec::new();
            let mut stabiliser = Vec::new();
            for &g in &elements {
                let y = index(grid_offset(group, g, x0)?);
                if y == index(x0) {
                    stabiliser.push(g);
                }
                if !seen[y] {
                    seen[y] = true;
                    orbit.push((y, g));
                }
            }
            let values = commutant(
                stabiliser
                    .iter()
                    .map(|&s| (rep_in.matrix(s), rep_out.matrix(s))),
                di,
                d_o,
            );
            let first = basis.len();
            for m in values {
                let mut k = vec![0.0; d_o * di * cells];
                for &(y, g) in &orbit {
                    let ky = rep_out.matrix(g) * &m * rep_in.matrix(group.inverse(g));
                    for a in 0..d_o {
                        for b in 0..di {
                            k[(a * di + b) * cells + y] = ky[(a, b)];
                        }
                    }
                }
                // Gram–Schmidt against this orbit's earlier kernels (the others have disjoint
                // support), so the basis is orthonormal whatever the representations.
                for done in &basis[first..] {
                    let done: &Vec<f64> = done;
                    let dot: f64 = k.iter().zip(done).map(|(a, b)| a * b).sum();
                    k.iter_mut().zip(done).for_each(|(a, b)| *a -= dot * b);
                }
                let norm = k.iter().map(|v| v * v).sum::<f64>().sqrt();
                for v in &mut k {
                    *v /= norm;
                    if v.abs() < 1e-12 {
                        *v = 0.0;
                    }
                }
                basis.push(k);
            }
        }
    }
    Ok(basis)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::group::{Embedding, Subgroup};

    fn g(name: &str) -> Group {
        name.parse().unwrap()
    }

    fn dim(a: &Representation, b: &Representation) -> usize {
        hom_basis(a, b).unwrap().len()
    }

    fn is_equivariant(w: &DMatrix<f64>, a: &Representation, b: &Representation) -> f64 {
        let grp = a.group();
        grp.elements()
            .map(|e| (w * a.matrix(e) - b.matrix(e) * w).abs().max())
            .fold(0.0, f64::max)
    }

    #[test]
    fn hom_dimensions_match_the_spec_table() {
        for name in ["c3", "c4", "c5", "c7", "c8", "d3", "d4", "d5", "d7", "d8"] {
            let grp = g(name);
            let t = Representation::trivial(grp);
            let s = Representation::standard(grp);
            let r = Representation::regular(grp);
            assert_eq!(dim(&t, &t), 1, "{name} trivial→trivial");
            assert_eq!(dim(&t, &r), 1, "{name} trivial→regular");
            assert_eq!(dim(&r, &t), 1, "{name} regular→trivial");
            assert_eq!(dim(&s, &r), 2, "{name} standard→regular");
            assert_eq!(dim(&r, &s), 2, "{name} regular→standard");
            let ss = if grp.is_dihedral() { 1 } else { 2 };
            assert_eq!(dim(&s, &s), ss, "{name} standard→standard");
            assert_eq!(dim(&t, &s), 0, "{name} trivial→standard");
            assert_eq!(dim(&s, &t), 0, "{name} standard→trivial");
            assert_eq!(dim(&r, &r), grp.order(), "{name} regular→regular");
        }
    }

    #[test]
    fn hom_dimension_equals_character_inner_product_for_all_pairs() {
        // dim_R Hom_G(V, W) = (1/|G|) Σ_g χ_V(g) χ_W(g): an independent oracle.
        for name in [
            "c1", "c2", "c3", "c4", "c6", "c8", "d1", "d2", "d3", "d4", "d6", "d8",
        ] {
            let grp = g(name);
            let reps = crate::representation::tests_support::all_representations(grp);
            for a in &reps {
                for b in &reps {
                    let inner: f64 = grp
                        .elements()
                        .map(|e| a.character(e) * b.character(e))
                        .sum::<f64>()
                        / grp.order() as f64;
                    assert_eq!(dim(a, b), inner.round() as usize, "{name}: {a} → {b}");
                }
            }
        }
    }

    #[test]
    fn basis_is_equivariant_and_orthonormal() {
        for name in ["c4", "d4", "c8", "d8", "d3"] {
            let grp = g(name);
            let reps = crate::representation::tests_support::all_representations(grp);
            for a in &reps {
                for b in &reps {
                    let basis = hom_basis(a, b).unwrap();
                    for (i, w) in basis.iter().enumerate() {
                        assert!(is_equivariant(w, a, b) < 1e-9, "{a} → {b}");
                        for (j, v) in basis.iter().enumerate() {
                            let dot = w.dot(v);
                            let expected = if i == j { 1.0 } else { 0.0 };
                            assert!((dot - expected).abs() < 1e-9);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn group_averaging_spans_the_same_space() {
        // Project random matrices with (1/|G|) Σ ρ_out(g) A ρ_in(g)⁻¹; the projections must
        // lie in the span of the solved basis and reach its full dimension.
        let grp = g("d4");
        let a = Representation::regular(grp);
        let b = Representation::direct_sum(&[
            Representation::standard(grp),
            Representation::trivial(grp),
        ])
        .unwrap();
        let basis = hom_basis(&a, &b).unwrap();
        let mut projected = Vec::new();
        let mut seed = 1u64;
        for _ in 0..2 * basis.len() + 2 {
            let m = DMatrix::from_fn(b.dim(), a.dim(), |_, _| {
                seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((seed >> 33) as f64 / (1u64 << 31) as f64) - 0.5
            });
            let mut avg = DMatrix::zeros(b.dim(), a.dim());
            for e in grp.elements() {
                avg += b.matrix(e) * &m * a.matrix(e).transpose();
            }
            avg /= grp.order() as f64;
            // Residual after projecting onto the basis.
            let mut res = avg.clone();
            for w in basis.iter() {
                res -= w * avg.dot(w);
            }
            assert!(res.abs().max() < 1e-9);
            projected.push(avg);
        }
        let stacked = DMatrix::from_fn(projected.len(), b.dim() * a.dim(), |i, j| {
            projected[i][(j / a.dim(), j % a.dim())]
        });
        assert_eq!(stacked.rank(1e-9), basis.len());
    }

    #[test]
    fn regular_convolution_indices_span_regular_to_regular() {
        for name in ["c4", "d4", "c8", "d8", "c5", "d3"] {
            let grp = g(name);
            let n = grp.order();
            let reg = Representation::regular(grp);
            let idx = regular_convolution_indices(grp);
            let mut mats = Vec::new();
            for p in 0..n {
                let w = DMatrix::from_fn(n, n, |r, c| if idx[r * n + c] == p { 1.0 } else { 0.0 });
                assert!(
                    is_equivariant(&w, &reg, &reg) == 0.0,
                    "{name}: convolution {p}"
                );
                mats.push(w);
            }
            let stacked = DMatrix::from_fn(n, n * n, |i, j| mats[i][(j / n, j % n)]);
            assert_eq!(stacked.rank(1e-9), n);
            assert_eq!(hom_basis(&reg, &reg).unwrap().len(), n);
        }
    }

    #[test]
    fn field_basis_places_blocks_and_builds_equivariant_weights() {
        let grp = g("d8");
        let t = Representation::trivial(grp);
        let s = Representation::standard(grp);
        let r = Representation::regular(grp);
        let fin = FieldType::new(grp, vec![s.clone(), t.clone(), t.clone()]).unwrap();
        let fout = FieldType::repeated(&r, 3);
        let basis = FieldBasis::new(&fin, &fout).unwrap();
        assert_eq!(basis.dim(), 3 * (2 + 1 + 1));
        let coefs: Vec<f64> = (0..basis.dim()).map(|i| (i as f64 * 0.37).sin()).collect();
        let w = basis.dense(&coefs).unwrap();
        assert_eq!(w.shape(), (48, 4));
        for e in grp.elements() {
            let err = (&w * fin.matrix(e) - fout.matrix(e) * &w).abs().max();
            assert!(err < 1e-9);
        }
        assert!(basis.dense(&coefs[1..]).is_err());
    }

    #[test]
    fn restricted_solver_gives_the_lifting_space() {
        // C4-regular camera features → D8-regular fields, equivariant only under C4 ≤ D8:
        // Hom_{C4}(reg_C4, Res reg_D8) has dimension 16·4/4 = 16 (Res reg_D8 = 4 reg_C4).
        let (c4, d8) = (g("c4"), g("d8"));
        let emb = Embedding::new(c4, d8).unwrap();
        let res = Representation::regular(d8).restrict(&emb).unwrap();
        let cam = Representation::regular(c4);
        assert_eq!(dim(&cam, &res), 16);
        // Frobenius reciprocity: Hom_{D8}(D8/H, regular) has dimension dim(D8/H) = 4.
        let reg = Representation::regular(d8);
        let quotient = Representation::quotient(&Subgroup::generated_by(
            d8,
            &[d8.rotation(4), d8.reflection(0).unwrap()],
        ));
        assert_eq!(quotient.dim(), 4);
        assert_eq!(dim(&quotient, &reg), 4);
    }

    #[test]
    fn mismatched_groups_are_errors() {
        let a = Representation::trivial(g("c4"));
        let b = Representation::trivial(g("d4"));
        assert!(hom_basis(&a, &b).is_err());
        assert!(FieldType::new(g("c4"), vec![b]).is_err());
    }

    #[test]
    fn grid_offsets_are_a_group_action_exact_wherever_the_plane_maps_the_grid_to_itself() {
        for name in ["c1", "c2", "c4", "d1", "d2", "d4", "c8", "d8"] {
            let grp = g(name);
            for x0 in -3i64..=3 {
                for x1 in -3i64..=3 {
                    let x = [x0, x1];
                    let rho = x0.abs().max(x1.abs());
                    for a in grp.elements() {
                        let ax = grid_offset(grp, a, x).unwrap();
                        // Stays on its square ring: a permutation of the kernel's cells.
                        assert_eq!(ax[0].abs().max(ax[1].abs()), rho, "{name} {a} {x:?}");
                        for b in grp.elements() {
                            let lhs = grid_offset(grp, grp.compose(a, b), x).unwrap();
                            let rhs = grid_offset(grp, a, grid_offset(grp, b, x).unwrap()).unwrap();
                            assert_eq!(lhs, rhs, "{name}: ({a})({b}) on {x:?}");
                        }
                        let exact = grp.act(a, [x0 as f64, x1 as f64]);
                        let on_grid = (exact[0] - exact[0].round()).abs() < 1e-9
                            && (exact[1] - exact[1].round()).abs() < 1e-9;
                        if a.rotation * 4 % grp.rotation_order() == 0 {
                            // 90° multiples and their reflections: the plane's own action.
                            let want = [exact[0].round() as i64, exact[1].round() as i64];
                            assert_eq!(ax, want, "{name} {a} {x:?}");
                        } else if x != [0, 0] {
                            // A 45° turn of a grid offset lands off the grid (or, on the
                            // diagonals, at another radius): the ring shift is the stand-in.
                            assert!(
                                !on_grid || exact[0].abs().max(exact[1].abs()) != rho as f64,
                                "{name} {a} {x:?}"
                            );
                        }
                    }
                }
            }
        }
        // r of C8 turns the 3×3 ring by one cell counter-clockwise: (1, 0) → (1, 1) → (0, 1).
        let c8 = g("c8");
        assert_eq!(grid_offset(c8, c8.rotation(1), [1, 0]).unwrap(), [1, 1]);
        assert_eq!(grid_offset(c8, c8.rotation(1), [1, 1]).unwrap(), [0, 1]);
        assert_eq!(grid_offset(c8, c8.rotation(1), [2, 1]).unwrap(), [1, 2]);
        let err = grid_offset(g("c6"), g("c6").rotation(1), [1, 0]).unwrap_err();
        assert!(err.to_string().contains("C6"), "{err}");
    }

    #[test]
    fn conv_bases_satisfy_the_kernel_constraint_and_have_the_expected_size() {
        for name in ["c4", "d4", "c2", "d1", "c8", "d8"] {
            let grp = g(name);
            let reps = [Representation::trivial(grp), Representation::regular(grp)];
            for a in &reps {
                for b in &reps {
                    let basis = conv_basis(a, b, 3).unwrap();
                    let (di, d_o) = (a.dim(), b.dim());
                    // Orthonormal, hence independent: with the counts below, a basis.
                    for (i, u) in basis.iter().enumerate() {
                        for (j, v) in basis.iter().enumerate() {
                            let dot: f64 = u.iter().zip(v).map(|(x, y)| x * y).sum();
                            let want = if i == j { 1.0 } else { 0.0 };
                            assert!((dot - want).abs() < 1e-9, "{name} {a}→{b} ⟨{i}, {j}⟩ {dot}");
                        }
                    }
                    for k in &basis {
                        for e in grp.elements() {
                            let (ri, ro) = (a.matrix(e), b.matrix(e));
                            for r in -1i64..=1 {
                                for c in -1i64..=1 {
                                    let at = |r: i64, c: i64| {
                                        let x = ((r + 1) * 3 + c + 1) as usize;
                                        DMatrix::from_fn(d_o, di, |p, q| k[(p * di + q) * 9 + x])
                                    };
                                    let m = grid_offset(grp, e, [r, c]).unwrap();
                                    let lhs = at(m[0], m[1]);
                                    let rhs = ro * at(r, c) * ri.transpose();
                                    assert!((lhs - rhs).abs().max() < 1e-9, "{name} {a}→{b} {e}");
                                }
                            }
                        }
                    }
                    // Regular → regular: a group convolution, |G| free values per offset orbit
                    // point… i.e. |G| · 9 in all (the group acts freely on the kernels).
                    if a.name() == "regular" && b.name() == "regular" {
                        assert_eq!(basis.len(), grp.order() * 9, "{name}");
                    }
                }
            }
            // Trivial → trivial: one value per orbit of the 3×3 offsets.
            let t = Representation::trivial(grp);
            let orbits = match name {
                "c8" | "d8" => 2, // the centre and the whole ring
                "c4" | "d4" => 3,
                "c2" => 5,
                _ => 6, // d1: the flip of the column pairs 3 columns… (r, c) ~ (r, −c)
            };
            assert_eq!(conv_basis(&t, &t, 3).unwrap().len(), orbits, "{name}");
        }
        // 5×5 under C8: the centre, the inner ring and the outer ring, whose 16 cells form two
        // orbits of the eighth-turn (shifts by 2 cells).
        let t8 = Representation::trivial(g("c8"));
        assert_eq!(conv_basis(&t8, &t8, 5).unwrap().len(), 4);
        let t6 = Representation::trivial(g("c6"));
        let err = conv_basis(&t6, &t6, 3).unwrap_err();
        assert!(
            err.to_string().contains("rotation order 1, 2, 4 or 8"),
            "{err}"
        );
        assert!(conv_basis(&t8, &t8, 4).is_err());
    }

    #[test]
    fn runs_group_consecutive_copies_and_name_the_type() {
        let d8 = g("d8");
        let (t, s) = (Representation::trivial(d8), Representation::standard(d8));
        let ty = FieldType::new(d8, vec![t.clone(), t.clone(), s.clone(), t.clone()]).unwrap();
        let runs = ty.runs();
        let counts: Vec<(String, usize, usize)> = runs
            .iter()
            .map(|r| (r.rep.name().to_owned(), r.count, r.channels()))
            .collect();
        assert_eq!(
            counts,
            [
                ("trivial".to_owned(), 2, 2),
                ("standard".to_owned(), 1, 2),
                ("trivial".to_owned(), 1, 1)
            ]
        );
        assert_eq!(ty.to_string(), "[2×trivial + 1×standard + 1×trivial] of D8");
        assert!(FieldType::new(d8, vec![]).unwrap().runs().is_empty());
    }
}
