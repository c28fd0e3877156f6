//! Real orthogonal representations `ρ: G → O(d)` of the finite groups `C_N` and `D_N`.
//!
//! A representation stores one `d×d` matrix per group element, in the group's element
//! order. Every constructor here yields an orthogonal representation; its `name` identifies
//! it uniquely within its group and keys the cache of equivariant bases.

use std::fmt;
use std::sync::Arc;

use nalgebra::DMatrix;

use crate::SymmetryError;
use crate::group::{Embedding, Group, Subgroup};

/// A real representation of a finite group, given by its matrices.
#[derive(Clone, Debug)]
pub struct Representation {
    group: Group,
    name: String,
    dim: usize,
    matrices: Arc<Vec<DMatrix<f64>>>,
}

impl PartialEq for Representation {
    fn eq(&self, other: &Self) -> bool {
        self.group == other.group && self.name == other.name
    }
}

impl Eq for Representation {}

impl Representation {
    fn from_fn(
        group: Group,
        name: String,
        dim: usize,
        f: impl Fn(crate::Element) -> DMatrix<f64>,
    ) -> Self {
        let matrices = group.elements().map(f).collect();
        Self {
            group,
            name,
            dim,
            matrices: Arc::new(matrices),
        }
    }

    /// The trivial representation: every element acts as `1` on `R¹`.
    pub fn trivial(group: Group) -> Self {
        Self::from_fn(group, "trivial".into(), 1, |_| DMatrix::identity(1, 1))
    }

    /// The sign representation of `D_N`: rotations act as `+1`, reflections as `−1`.
    ///
    /// # Errors
    /// [`SymmetryError::InvalidRepresentation`] for a cyclic group, which has no reflections.
    pub fn sign(group: Group) -> Result<Self, SymmetryError> {
        if !group.is_dihedral() {
            return Err(SymmetryError::InvalidRepresentation(format!(
                "the sign representation needs a dihedral group, found {group}"
            )));
        }
        Ok(Self::from_fn(group, "sign".into(), 1, |e| {
            DMatrix::from_element(1, 1, if e.flip { -1.0 } else { 1.0 })
        }))
    }

    /// The standard representation: the group's own action on `R²` by rotation and
    /// reflection matrices (positions, displacements and continuous actions are of this type).
    pub fn standard(group: Group) -> Self {
        Self::from_fn(group, "standard".into(), 2, |e| {
            let m = group.matrix(e);
            DMatrix::from_row_slice(2, 2, &[m[0][0], m[0][1], m[1][0], m[1][1]])
        })
    }

    /// The irreducible representation of frequency `k`, for `0 ≤ k ≤ N/2`.
    ///
    /// * `k = 0`: the trivial representation.
    /// * `0 < k < N/2`: 2-d, `r ↦ R(2πk/N)`, `f ↦ diag(1, −1)` (`k = 1` is the standard one).
    /// * `k = N/2` (N even): 1-d, `r ↦ −1`, `f ↦ +1`.
    ///
    /// With [`Representation::trivial`], [`Representation::sign`] and, for even `N` in `D_N`,
    /// `irrep(N/2) ⊗ sign` (see [`Representation::irrep_signed`]) these are all real irreps.
    ///
    /// # Errors
    /// [`SymmetryError::InvalidRepresentation`] when `2k > N`.
    pub fn irrep(group: Group, k: usize) -> Result<Self, SymmetryError> {
        Self::frequency(group, k, false)
    }

    /// For `D_N`: the irrep of frequency `k` tensored with the sign representation. For
    /// `0 < k < N/2` this is isomorphic to `irrep(k)`; for `k = 0` it is the sign
    /// representation and for `k = N/2` the fourth 1-d irrep (`r ↦ −1`, `f ↦ −1`).
    ///
    /// # Errors
    /// [`SymmetryError::InvalidRepresentation`] for a cyclic group or `2k > N`.
    pub fn irrep_signed(group: Group, k: usize) -> Result<Self, SymmetryError> {
        if !group.is_dihedral() {
            return Err(SymmetryError::InvalidRepresentation(format!(
                "a signed irrep needs a dihedral group, found {group}"
            )));
        }
        Self::frequency(group, k, true)
    }

    fn frequency(group: Group, k: usize, signed: bool) -> Result<Self, SymmetryError> {
        let n = group.rotation_order();
        if 2 * k > n {
            return Err(SymmetryError::InvalidRepresentation(format!(
                "expected an irrep frequency k with 2k ≤ N = {n} for {group}, found k = {k}"
            )));
        }
        let sign = move |e: crate::Element| if signed && e.flip { -1.0 } else { 1.0 };
        let name = if signed {
            format!("irrep{k}*sign")
        } else {
            format!("irrep{k}")
        };
        if k == 0 || 2 * k == n {
            return Ok(Self::from_fn(group, name, 1, move |e| {
                let r = if k == 0 || e.rotation % 2 == 0 {
                    1.0
                } else {
                    -1.0
                };
                DMatrix::from_element(1, 1, r * sign(e))
            }));
        }
        let freq = Group::cyclic(n).expect("N ≥ 1");
        Ok(Self::from_fn(group, name, 2, move |e| {
            let m = freq.matrix(freq.rotation(e.rotation * k));
            let f = if e.flip { -1.0 } else { 1.0 };
            let s = sign(e);
            DMatrix::from_row_slice(
                2,
                2,
                &[m[0][0] * s, m[0][1] * f * s, m[1][0] * s, m[1][1] * f * s],
            )
        }))
    }

    /// The regular representation on `R^|G|`: `ρ(g) e_h = e_{gh}`, a permutation matrix.
    pub fn regular(group: Group) -> Self {
        let order = group.order();
        Self::from_fn(group, "regular".into(), order, |g| {
            let mut m = DMatrix::zeros(order, order);
            for h in group.elements() {
                m[(group.index(group.compose(g, h)), group.index(h))] = 1.0;
            }
            m
        })
    }

    /// The quotient representation on the left cosets `G/H`: `ρ(g) e_{xH} = e_{gxH}`.
    ///
    /// For example `D4` acting on the 4 grid actions is the quotient by `{e, f}`, and
    /// `C8` acts on them through the quotient by `{e, r^4}`.
    pub fn quotient(subgroup: &Subgroup) -> Self {
        let group = subgroup.group();
        let cosets = subgroup.left_cosets();
        let mut coset_of = vec![0; group.order()];
        for (c, members) in cosets.iter().enumerate() {
            for &m in members {
                coset_of[m] = c;
            }
        }
        let dim = cosets.len();
        let name = format!("quotient{}", subgroup.name());
        Self::from_fn(group, name, dim, |g| {
            let mut m = DMatrix::zeros(dim, dim);
            for (c, members) in cosets.iter().enumerate() {
                let x = group.element(members[0]);
                m[(coset_of[group.index(group.compose(g, x))], c)] = 1.0;
            }
            m
        })
    }

    /// How the group acts on the 4 grid actions in the 4abs-cc order (`N, W, S, E`,
    /// `docs/conventions.md`): the quotient by `⟨r^4⟩` (index 4) for `C_N` and by `⟨r^4, f⟩` for `D_N`, so the
    /// rotation `r` shifts action `a` to `a + 1 mod 4`, and `f` (which flips the column
    /// coordinate) swaps W and E. For C4 this is the regular representation and for D4 the
    /// geometric action on the four moves; for C8 and D8 the 45° rotation acts as a quarter
    /// turn of the actions (the structure of the quotient, not a geometric rotation — a 45°
    /// move is not one of the four), so the 90° rotation `r²` turns them by a half, not a
    /// quarter: planners act on the moves through the 90° subgroup
    /// ([`Group::grid_subgroup`](crate::Group::grid_subgroup)) instead.
    ///
    /// # Errors
    /// [`SymmetryError::InvalidRepresentation`] when `N` is not a multiple of 4.
    pub fn grid_actions(group: Group) -> Result<Self, SymmetryError> {
        let n = group.rotation_order();
        if !n.is_multiple_of(4) {
            return Err(SymmetryError::InvalidRepresentation(format!(
                "4 grid actions need a group whose rotation order is a multiple of 4 (C4, D4, \
                 C8, D8, …), found {group}"
            )));
        }
        let mut generators = vec![group.rotation(4 % n)];
        if group.is_dihedral() {
            generators.push(group.reflection(0)?);
        }
        let rep = Self::quotient(&crate::Subgroup::generated_by(group, &generators));
        debug_assert_eq!(rep.dim(), 4);
        Ok(rep)
    }

    /// The direct sum `ρ_1 ⊕ … ⊕ ρ_n` (block-diagonal matrices).
    ///
    /// # Errors
    /// [`SymmetryError::GroupMismatch`] when the parts belong to different groups;
    /// [`SymmetryError::InvalidRepresentation`] when `parts` is empty.
    pub fn direct_sum(parts: &[Representation]) -> Result<Self, SymmetryError> {
        let first = parts.first().ok_or_else(|| {
            SymmetryError::InvalidRepresentation(
                "a direct sum needs at least one representation, found none".into(),
            )
        })?;
        let group = first.group;
        for p in parts {
            if p.group != group {
                return Err(SymmetryError::GroupMismatch {
                    expected: group,
                    found: p.group,
                });
            }
        }
        let dim = parts.iter().map(|p| p.dim).sum();
        let names: Vec<&str> = parts.iter().map(|p| p.name.as_str()).collect();
        let name = format!("sum({})", names.join(","));
        Ok(Self::from_fn(group, name, dim, |g| {
            let mut m = DMatrix::zeros(dim, dim);
            let mut offset = 0;
            for p in parts {
                m.view_mut((offset, offset), (p.dim, p.dim))
                    .copy_from(p.matrix(g));
                offset += p.dim;
            }
            m
        }))
    }

    /// The restriction `Res^G_H ρ` to a subgroup `H` given by an embedding `H → G`.
    ///
    /// # Errors
    /// [`SymmetryError::GroupMismatch`] when the embedding's parent is not this group.
    pub fn restrict(&self, embedding: &Embedding) -> Result<Self, SymmetryError> {
        if embedding.parent() != self.group {
            return Err(SymmetryError::GroupMismatch {
                expected: self.group,
                found: embedding.parent(),
            });
        }
        let name = format!("res[{}<{}]({})", embedding.sub(), self.group, self.name);
        Ok(Self::from_fn(embedding.sub(), name, self.dim, |h| {
            self.matrix(embedding.map(h)).clone()
        }))
    }

    /// The group this representation is of.
    pub fn group(&self) -> Group {
        self.group
    }

    /// Its identifying name within the group (`regular`, `standard`, `sum(...)`, …).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The dimension `d`.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// `ρ(g)`, a `d×d` orthogonal matrix.
    pub fn matrix(&self, g: crate::Element) -> &DMatrix<f64> {
        &self.matrices[self.group.index(g)]
    }

    /// The character `χ(g) = tr ρ(g)`.
    pub fn character(&self, g: crate::Element) -> f64 {
        self.matrix(g).trace()
    }

    /// How many times the trivial irrep occurs: `(1/|G|) Σ_g χ(g)`. A field may carry a
    /// bias only when this is positive.
    pub fn trivial_multiplicity(&self) -> usize {
        let sum: f64 = self.group.elements().map(|g| self.character(g)).sum();
        (sum / self.group.order() as f64).round() as usize
    }

    /// Whether every matrix is a permutation matrix (regular, quotient, trivial and sums of
    /// them). Pointwise nonlinearities commute only with such representations.
    pub fn is_permutation(&self) -> bool {
        self.matrices.iter().all(|m| {
            m.iter().all(|&x| x == 0.0 || x == 1.0)
                && m.row_iter()
                    .all(|r| r.iter().filter(|&&x| x == 1.0).count() == 1)
        })
    }
}

impl fmt::Display for Representation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.group, self.name)
    }
}

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;

    /// Every kind of representation the crate builds, for exhaustive tests.
    pub(crate) fn all_representations(group: Group) -> Vec<Representation> {
        let n = group.rotation_order();
        let mut reps = vec![
            Representation::trivial(group),
            Representation::standard(group),
            Representation::regular(group),
        ];
        for k in 0..=n / 2 {
            reps.push(Representation::irrep(group, k).unwrap());
        }
        if group.is_dihedral() {
            reps.push(Representation::sign(group).unwrap());
            reps.push(Representation::irrep_signed(group, n / 2).unwrap());
            let h = Subgroup::generated_by(group, &[group.reflection(0).unwrap()]);
            reps.push(Representation::quotient(&h));
        }
        if n.is_multiple_of(2) {
            let h = Subgroup::generated_by(group, &[group.rotation(n / 2)]);
            reps.push(Representation::quotient(&h));
        }
        reps.push(
            Representation::direct_sum(&[
                Representation::trivial(group),
                Representation::standard(group),
                Representation::regular(group),
            ])
            .unwrap(),
        );
        reps
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::all_representations;
    use super::*;

    fn groups() -> Vec<Group> {
        let mut gs = Vec::new();
        for n in 1..=8 {
            gs.push(Group::cyclic(n).unwrap());
            gs.push(Group::dihedral(n).unwrap());
        }
        gs
    }

    fn max_abs_diff(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
        (a - b).abs().max()
    }

    #[test]
    fn every_representation_is_a_homomorphism_over_all_pairs() {
        for g in groups() {
            for rep in all_representations(g) {
                assert!(
                    max_abs_diff(
                        rep.matrix(g.identity()),
                        &DMatrix::identity(rep.dim(), rep.dim())
                    ) < 1e-12
                );
                for a in g.elements() {
                    for b in g.elements() {
                        let lhs = rep.matrix(g.compose(a, b));
                        let rhs = rep.matrix(a) * rep.matrix(b);
                        assert!(
                            max_abs_diff(lhs, &rhs) < 1e-12,
                            "{rep}: ρ({a}·{b}) ≠ ρ({a})ρ({b})"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn every_representation_is_orthogonal() {
        for g in groups() {
            for rep in all_representations(g) {
                for a in g.elements() {
                    let m = rep.matrix(a);
                    let id = DMatrix::identity(rep.dim(), rep.dim());
                    assert!(
                        max_abs_diff(&(m.transpose() * m), &id) < 1e-12,
                        "{rep} at {a}"
                    );
                }
            }
        }
    }

    #[test]
    fn irreps_have_unit_norm_characters() {
        // ⟨χ, χ⟩ = 1 for real irreps of real type; 2 for the 2-d irreps of C_N (complex type).
        for g in groups() {
            let n = g.rotation_order();
            for k in 0..=n / 2 {
                let rep = Representation::irrep(g, k).unwrap();
                let norm: f64 =
                    g.elements().map(|e| rep.character(e).powi(2)).sum::<f64>() / g.order() as f64;
                let expected = if rep.dim() == 2 && !g.is_dihedral() {
                    2.0
                } else {
                    1.0
                };
                assert!((norm - expected).abs() < 1e-9, "{rep}: ⟨χ,χ⟩ = {norm}");
            }
        }
    }

    #[test]
    fn irrep_one_is_the_standard_representation() {
        for g in groups().into_iter().filter(|g| g.rotation_order() >= 3) {
            let a = Representation::irrep(g, 1).unwrap();
            let b = Representation::standard(g);
            for e in g.elements() {
                assert!(max_abs_diff(a.matrix(e), b.matrix(e)) < 1e-12);
            }
        }
    }

    #[test]
    fn d4_on_four_actions_is_a_quotient_by_a_reflection() {
        // Actions 0: N, 1: W, 2: S, 3: E. r shifts a → a+1; f (col flip) swaps W and E.
        let d4 = Group::dihedral(4).unwrap();
        let h = Subgroup::generated_by(d4, &[d4.reflection(0).unwrap()]);
        let q = Representation::quotient(&h);
        assert_eq!(q.dim(), 4);
        let r = q.matrix(d4.rotation(1));
        for a in 0..4 {
            assert_eq!(r[((a + 1) % 4, a)], 1.0);
        }
        let f = q.matrix(d4.reflection(0).unwrap());
        let images: Vec<usize> = (0..4)
            .map(|a| (0..4).find(|&b| f[(b, a)] == 1.0).unwrap())
            .collect();
        assert_eq!(images, [0, 3, 2, 1]);
        assert!(q.is_permutation());
    }

    #[test]
    fn restriction_agrees_with_the_subgroup() {
        let d8 = Group::dihedral(8).unwrap();
        let c4 = Group::cyclic(4).unwrap();
        let emb = Embedding::new(c4, d8).unwrap();
        let reg = Representation::regular(d8);
        let res = reg.restrict(&emb).unwrap();
        assert_eq!(res.group(), c4);
        assert_eq!(res.dim(), 16);
        for h in c4.elements() {
            assert_eq!(res.matrix(h), reg.matrix(emb.map(h)));
        }
        let wrong = Embedding::new(c4, Group::cyclic(8).unwrap()).unwrap();
        assert!(reg.restrict(&wrong).is_err());
    }

    #[test]
    fn trivial_multiplicities() {
        let d8 = Group::dihedral(8).unwrap();
        assert_eq!(Representation::regular(d8).trivial_multiplicity(), 1);
        assert_eq!(Representation::standard(d8).trivial_multiplicity(), 0);
        assert_eq!(Representation::trivial(d8).trivial_multiplicity(), 1);
        assert!(!Representation::standard(d8).is_permutation());
        assert!(Representation::regular(d8).is_permutation());
    }

    #[test]
    fn invalid_requests_are_errors() {
        let c4 = Group::cyclic(4).unwrap();
        assert!(Representation::sign(c4).is_err());
        assert!(Representation::irrep(c4, 3).is_err());
        assert!(Representation::direct_sum(&[]).is_err());
        let d4 = Group::dihedral(4).unwrap();
        let mixed =
            Representation::direct_sum(&[Representation::trivial(c4), Representation::trivial(d4)]);
        assert!(matches!(mixed, Err(SymmetryError::GroupMismatch { .. })));
    }

    /// The action permutation of `ρ(g)`: `perm[a]` is the action that `a` becomes.
    fn permutation(m: &DMatrix<f64>) -> Vec<usize> {
        (0..m.ncols())
            .map(|a| (0..m.nrows()).find(|&b| m[(b, a)] == 1.0).unwrap())
            .collect()
    }

    #[test]
    fn grid_actions_turn_with_the_rotation_and_flip_with_the_reflection() {
        // The moves of docs/conventions.md in (Δrow, Δcol).
        let moves = [[-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [0.0, 1.0]];
        for name in ["c4", "d4", "c8", "d8", "c12", "d16"] {
            let g: Group = name.parse().unwrap();
            let rep = Representation::grid_actions(g).unwrap();
            assert_eq!(rep.dim(), 4, "{name}");
            assert!(rep.is_permutation());
            assert_eq!(
                permutation(rep.matrix(g.rotation(1))),
                [1, 2, 3, 0],
                "{name}"
            );
            if g.is_dihedral() {
                // f: (row, col) ↦ (row, −col) keeps N and S and swaps W and E.
                let f = g.reflection(0).unwrap();
                assert_eq!(permutation(rep.matrix(f)), [0, 3, 2, 1], "{name}");
            }
            // For the 90° groups the permutation is the geometric action on the moves.
            if g.rotation_order() == 4 {
                for e in g.elements() {
                    let perm = permutation(rep.matrix(e));
                    for (a, m) in moves.iter().enumerate() {
                        let turned = g.act(e, *m);
                        assert_eq!(turned, moves[perm[a]], "{name}: {e} on action {a}");
                    }
                }
            }
        }
        // For C4 it is the regular representation itself.
        let c4: Group = "c4".parse().unwrap();
        let (actions, regular) = (
            Representation::grid_actions(c4).unwrap(),
            Representation::regular(c4),
        );
        for e in c4.elements() {
            assert_eq!(actions.matrix(e), regular.matrix(e));
        }
        for name in ["c3", "d6", "c2"] {
            let g: Group = name.parse().unwrap();
            assert!(Representation::grid_actions(g).is_err(), "{name}");
        }
        // C8's quotient turns the moves by a half on the 90° rotation r², where the moves
        // themselves turn by a quarter — why planners use the 90° subgroup's action.
        let c8: Group = "c8".parse().unwrap();
        let rep = Representation::grid_actions(c8).unwrap();
        assert_eq!(permutation(rep.matrix(c8.rotation(2))), [2, 3, 0, 1]);
        let geometric = Representation::grid_actions(c8.grid_subgroup().sub()).unwrap();
        assert_eq!(permutation(geometric.matrix(c4.rotation(1))), [1, 2, 3, 0]);
    }
}
