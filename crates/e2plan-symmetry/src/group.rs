//! The finite subgroups of O(2): cyclic groups `C_N` and dihedral groups `D_N`.
//!
//! An element is `r^k f^j` with `k ∈ Z_N` and `j ∈ {0, 1}`: a rotation by `2πk/N`, preceded
//! by the flip `f` of the second coordinate when `j = 1`. The product is
//!
//! ```text
//! (j1, k1) · (j2, k2) = (j1 xor j2, k1 + (−1)^{j1} k2 mod N)
//! ```
//!
//! Elements are numbered with all rotations first, then all reflections:
//! index `= j·N + k`.

use std::fmt;
use std::str::FromStr;

use crate::SymmetryError;

/// A finite subgroup of O(2): `C_N` (rotations only) or `D_N` (rotations and reflections).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Group {
    rotations: usize,
    reflections: bool,
}

/// One element `r^rotation f^flip` of a [`Group`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Element {
    /// Whether the element contains the flip `f` (always `false` in `C_N`).
    pub flip: bool,
    /// The rotation exponent `k ∈ 0..N`.
    pub rotation: usize,
}

impl Group {
    /// The cyclic group `C_N` of rotations by multiples of `2π/N`.
    ///
    /// # Errors
    /// [`SymmetryError::InvalidGroup`] when `n == 0`.
    pub fn cyclic(n: usize) -> Result<Self, SymmetryError> {
        Self::new(n, false)
    }

    /// The dihedral group `D_N` (order `2N`) of rotations and reflections.
    ///
    /// # Errors
    /// [`SymmetryError::InvalidGroup`] when `n == 0`.
    pub fn dihedral(n: usize) -> Result<Self, SymmetryError> {
        Self::new(n, true)
    }

    fn new(rotations: usize, reflections: bool) -> Result<Self, SymmetryError> {
        if rotations == 0 {
            return Err(SymmetryError::InvalidGroup(format!(
                "expected a rotation order N ≥ 1 for {}N, found 0",
                if reflections { "D" } else { "C" }
            )));
        }
        Ok(Self {
            rotations,
            reflections,
        })
    }

    /// `N`, the number of rotations.
    pub fn rotation_order(&self) -> usize {
        self.rotations
    }

    /// Whether the group contains reflections (`D_N`).
    pub fn is_dihedral(&self) -> bool {
        self.reflections
    }

    /// `|G|`: `N` for `C_N`, `2N` for `D_N`.
    pub fn order(&self) -> usize {
        if self.reflections {
            2 * self.rotations
        } else {
            self.rotations
        }
    }

    /// The identity element.
    pub fn identity(&self) -> Element {
        Element {
            flip: false,
            rotation: 0,
        }
    }

    /// The rotation `r^k` (k is reduced modulo N).
    pub fn rotation(&self, k: usize) -> Element {
        Element {
            flip: false,
            rotation: k % self.rotations,
        }
    }

    /// The reflection `r^k f`.
    ///
    /// # Errors
    /// [`SymmetryError::NotInGroup`] for a cyclic group.
    pub fn reflection(&self, k: usize) -> Result<Element, SymmetryError> {
        if !self.reflections {
            return Err(SymmetryError::NotInGroup(format!(
                "{self} has no reflections, asked for r^{k} f"
            )));
        }
        Ok(Element {
            flip: true,
            rotation: k % self.rotations,
        })
    }

    /// The element with the given index (rotations first, then reflections).
    ///
    /// # Panics
    /// When `index >= self.order()`; indices come from [`Group::index`] or `0..order()`.
    pub fn element(&self, index: usize) -> Element {
        assert!(index < self.order(), "element index {index} out of range");
        Element {
            flip: index >= self.rotations,
            rotation: index % self.rotations,
        }
    }

    /// The index of an element: `j·N + k`.
    pub fn index(&self, e: Element) -> usize {
        usize::from(e.flip) * self.rotations + e.rotation
    }

    /// All elements in index order.
    pub fn elements(&self) -> impl ExactSizeIterator<Item = Element> + '_ {
        (0..self.order()).map(|i| self.element(i))
    }

    /// The product `a · b` (apply `b` first, then `a`).
    pub fn compose(&self, a: Element, b: Element) -> Element {
        let n = self.rotations;
        let k2 = if a.flip {
            (n - b.rotation) % n
        } else {
            b.rotation
        };
        Element {
            flip: a.flip ^ b.flip,
            rotation: (a.rotation + k2) % n,
        }
    }

    /// The inverse `a⁻¹`. Reflections are involutions; `(r^k)⁻¹ = r^{−k}`.
    pub fn inverse(&self, a: Element) -> Element {
        if a.flip {
            a
        } else {
            self.rotation(self.rotations - a.rotation)
        }
    }

    /// The largest subgroup that maps the square grid `Z²` onto itself — rotations by
    /// multiples of 90° that the group contains, with its reflections — as an embedding:
    /// `C_gcd(N,4)` (`D_gcd(N,4)`); C4 in C8, D4 in D8, the group itself for C4 and D4.
    pub fn grid_subgroup(&self) -> Embedding {
        let k = if self.rotations.is_multiple_of(4) {
            4
        } else if self.rotations.is_multiple_of(2) {
            2
        } else {
            1
        };
        let sub = Self {
            rotations: k,
            reflections: self.reflections,
        };
        Embedding::new(sub, *self).expect("k divides N")
    }

    /// Generators: `[r]` for `C_N`, `[r, f]` for `D_N`.
    pub fn generators(&self) -> Vec<Element> {
        let mut gens = vec![self.rotation(1)];
        if self.reflections {
            gens.push(Element {
                flip: true,
                rotation: 0,
            });
        }
        gens
    }

    /// The 2×2 orthogonal matrix by which `e` acts on `R²`: `R(2πk/N) · F^j` with
    /// `F = diag(1, −1)`. Row-major `[[a, b], [c, d]]`.
    pub fn matrix(&self, e: Element) -> [[f64; 2]; 2] {
        let theta = 2.0 * std::f64::consts::PI * e.rotation as f64 / self.rotations as f64;
        let (s, c) = exact_sin_cos(theta, e.rotation, self.rotations);
        if e.flip {
            [[c, s], [s, -c]]
        } else {
            [[c, -s], [s, c]]
        }
    }

    /// Applies `e` to a point of the plane.
    pub fn act(&self, e: Element, p: [f64; 2]) -> [f64; 2] {
        let m = self.matrix(e);
        [
            m[0][0] * p[0] + m[0][1] * p[1],
            m[1][0] * p[0] + m[1][1] * p[1],
        ]
    }

    /// The order of an element: the least `m ≥ 1` with `e^m = 1`.
    pub fn element_order(&self, e: Element) -> usize {
        let mut acc = e;
        let mut m = 1;
        while acc != self.identity() {
            acc = self.compose(acc, e);
            m += 1;
        }
        m
    }
}

/// `sin θ, cos θ` with exact zeros and ones at multiples of 90°, so that C4 and D4 act on
/// integer grids without round-off.
fn exact_sin_cos(theta: f64, k: usize, n: usize) -> (f64, f64) {
    if (4 * k).is_multiple_of(n) {
        match (4 * k / n) % 4 {
            0 => (0.0, 1.0),
            1 => (1.0, 0.0),
            2 => (0.0, -1.0),
            _ => (-1.0, 0.0),
        }
    } else {
        theta.sin_cos()
    }
}

impl fmt::Display for Group {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let letter = if self.reflections { 'D' } else { 'C' };
        write!(f, "{letter}{}", self.rotations)
    }
}

impl FromStr for Group {
    type Err = SymmetryError;

    /// Parses `c4`, `C8`, `d8`, `D4`, …
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || {
            SymmetryError::InvalidGroup(format!(
                "expected a group name like c4, c8, d4 or d8, found '{s}'"
            ))
        };
        let mut chars = s.chars();
        let letter = chars.next().ok_or_else(bad)?;
        let n: usize = chars.as_str().parse().map_err(|_| bad())?;
        match letter {
            'c' | 'C' => Group::cyclic(n),
            'd' | 'D' => Group::dihedral(n),
            _ => Err(bad()),
        }
    }
}

/// Serialised by name (`"D8"`), as written and parsed by `Display` / `FromStr`.
impl serde::Serialize for Group {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Group {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let name = String::deserialize(deserializer)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

impl fmt::Display for Element {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.rotation, self.flip) {
            (0, false) => write!(f, "e"),
            (k, false) => write!(f, "r^{k}"),
            (0, true) => write!(f, "f"),
            (k, true) => write!(f, "r^{k} f"),
        }
    }
}

/// A subgroup `H ≤ G`, stored as the sorted indices of its elements in `G`.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Subgroup {
    group: Group,
    members: Vec<usize>,
}

impl Subgroup {
    /// The subgroup of `group` generated by `generators` (closure under the product).
    pub fn generated_by(group: Group, generators: &[Element]) -> Self {
        let mut member = vec![false; group.order()];
        member[group.index(group.identity())] = true;
        let mut frontier = vec![group.identity()];
        while let Some(x) = frontier.pop() {
            for &g in generators {
                let y = group.compose(x, g);
                let iy = group.index(y);
                if !member[iy] {
                    member[iy] = true;
                    frontier.push(y);
                }
            }
        }
        let members = (0..group.order()).filter(|&i| member[i]).collect();
        Self { group, members }
    }

    /// The ambient group `G`.
    pub fn group(&self) -> Group {
        self.group
    }

    /// Indices (in `G`) of the subgroup's elements, sorted.
    pub fn members(&self) -> &[usize] {
        &self.members
    }

    /// `|H|`.
    pub fn order(&self) -> usize {
        self.members.len()
    }

    /// Whether `e` lies in the subgroup.
    pub fn contains(&self, e: Element) -> bool {
        self.members.binary_search(&self.group.index(e)).is_ok()
    }

    /// The left cosets `gH`, each as sorted element indices, ordered by their smallest member.
    pub fn left_cosets(&self) -> Vec<Vec<usize>> {
        let g = self.group;
        let mut coset_of = vec![usize::MAX; g.order()];
        let mut cosets = Vec::new();
        for i in 0..g.order() {
            if coset_of[i] != usize::MAX {
                continue;
            }
            let x = g.element(i);
            let mut coset: Vec<usize> = self
                .members
                .iter()
                .map(|&h| g.index(g.compose(x, g.element(h))))
                .collect();
            coset.sort_unstable();
            for &c in &coset {
                coset_of[c] = cosets.len();
            }
            cosets.push(coset);
        }
        cosets
    }

    /// A short name such as `<r^2, f>` used to identify quotient representations.
    pub fn name(&self) -> String {
        let parts: Vec<String> = self
            .members
            .iter()
            .map(|&i| self.group.element(i).to_string())
            .collect();
        format!("{{{}}}", parts.join(","))
    }
}

/// An injective homomorphism `H → G` identifying `H` with a subgroup of `G`:
/// `C_K ≤ C_N`, `C_K ≤ D_N` and `D_K ≤ D_N` for `K | N`, with `r_H ↦ r_G^{N/K}` and `f ↦ f`.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Embedding {
    sub: Group,
    parent: Group,
    image: Vec<usize>,
}

impl Embedding {
    /// The standard embedding of `sub` into `parent`.
    ///
    /// # Errors
    /// [`SymmetryError::NotASubgroup`] when `K ∤ N`, or a dihedral group into a cyclic one.
    pub fn new(sub: Group, parent: Group) -> Result<Self, SymmetryError> {
        let (k, n) = (sub.rotation_order(), parent.rotation_order());
        if n % k != 0 || (sub.is_dihedral() && !parent.is_dihedral()) {
            return Err(SymmetryError::NotASubgroup { sub, parent });
        }
        let step = n / k;
        let image = sub
            .elements()
            .map(|e| {
                parent.index(Element {
                    flip: e.flip,
                    rotation: e.rotation * step,
                })
            })
            .collect();
        Ok(Self { sub, parent, image })
    }

    /// `H`.
    pub fn sub(&self) -> Group {
        self.sub
    }

    /// `G`.
    pub fn parent(&self) -> Group {
        self.parent
    }

    /// The image in `G` of an element of `H`.
    pub fn map(&self, h: Element) -> Element {
        self.parent.element(self.image[self.sub.index(h)])
    }

    /// The image of `H` as a [`Subgroup`] of `G`.
    pub fn subgroup(&self) -> Subgroup {
        let gens: Vec<Element> = self.sub.generators().iter().map(|&h| self.map(h)).collect();
        Subgroup::generated_by(self.parent, &gens)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn groups() -> Vec<Group> {
        let mut gs = Vec::new();
        for n in 1..=9 {
            gs.push(Group::cyclic(n).unwrap());
            gs.push(Group::dihedral(n).unwrap());
        }
        gs.push(Group::cyclic(16).unwrap());
        gs.push(Group::dihedral(12).unwrap());
        gs
    }

    #[test]
    fn group_axioms_hold_for_every_triple() {
        for g in groups() {
            let e = g.identity();
            for a in g.elements() {
                assert_eq!(g.compose(e, a), a, "{g}: left identity");
                assert_eq!(g.compose(a, e), a, "{g}: right identity");
                assert_eq!(g.compose(a, g.inverse(a)), e, "{g}: inverse of {a}");
                assert_eq!(g.compose(g.inverse(a), a), e, "{g}: inverse of {a}");
                for b in g.elements() {
                    for c in g.elements() {
                        assert_eq!(
                            g.compose(g.compose(a, b), c),
                            g.compose(a, g.compose(b, c)),
                            "{g}: associativity on {a}, {b}, {c}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn element_numbering_is_rotations_then_reflections() {
        let d4 = Group::dihedral(4).unwrap();
        assert_eq!(d4.order(), 8);
        let names: Vec<String> = d4.elements().map(|e| e.to_string()).collect();
        assert_eq!(
            names,
            ["e", "r^1", "r^2", "r^3", "f", "r^1 f", "r^2 f", "r^3 f"]
        );
        for (i, e) in d4.elements().enumerate() {
            assert_eq!(d4.index(e), i);
        }
    }

    #[test]
    fn product_follows_the_spec_formula() {
        // (j1,k1)(j2,k2) = (j1 xor j2, k1 + (-1)^j1 k2 mod N), checked by hand for D5.
        let d5 = Group::dihedral(5).unwrap();
        let a = d5.reflection(1).unwrap(); // r f
        let b = d5.rotation(2); // r^2
        assert_eq!(d5.compose(a, b), d5.reflection(4).unwrap()); // 1 - 2 = -1 = 4
        assert_eq!(d5.compose(b, a), d5.reflection(3).unwrap()); // 2 + 1 = 3
    }

    #[test]
    fn grid_subgroups_are_the_90_degree_elements() {
        for (name, sub) in [
            ("c8", "C4"),
            ("d8", "D4"),
            ("c4", "C4"),
            ("d4", "D4"),
            ("c12", "C4"),
            ("d6", "D2"),
            ("c3", "C1"),
        ] {
            let g: Group = name.parse().unwrap();
            let e = g.grid_subgroup();
            assert_eq!(e.sub().to_string(), sub, "{name}");
            // Its image is exactly the elements whose matrices are integer (map Z² to Z²).
            for x in g.elements() {
                let m = g.matrix(x);
                let integer = m.iter().flatten().all(|v| (v - v.round()).abs() < 1e-12);
                assert_eq!(e.subgroup().contains(x), integer, "{name} {x}");
            }
        }
    }

    #[test]
    fn action_on_the_plane_is_a_homomorphism() {
        for g in groups() {
            for a in g.elements() {
                for b in g.elements() {
                    let p = [0.3, -1.7];
                    let lhs = g.act(g.compose(a, b), p);
                    let rhs = g.act(a, g.act(b, p));
                    assert!((lhs[0] - rhs[0]).abs() < 1e-12 && (lhs[1] - rhs[1]).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn quarter_turn_maps_north_to_west() {
        // docs/conventions.md: [[0,-1],[1,0]] on (row, col); N = (-1, 0) goes to W = (0, -1).
        let c4 = Group::cyclic(4).unwrap();
        assert_eq!(c4.matrix(c4.rotation(1)), [[0.0, -1.0], [1.0, 0.0]]);
        assert_eq!(c4.act(c4.rotation(1), [-1.0, 0.0]), [0.0, -1.0]);
        // f flips the second coordinate.
        let d4 = Group::dihedral(4).unwrap();
        assert_eq!(d4.act(d4.reflection(0).unwrap(), [2.0, 3.0]), [2.0, -3.0]);
    }

    #[test]
    fn element_orders() {
        let d8 = Group::dihedral(8).unwrap();
        assert_eq!(d8.element_order(d8.rotation(1)), 8);
        assert_eq!(d8.element_order(d8.rotation(2)), 4);
        assert_eq!(d8.element_order(d8.rotation(4)), 2);
        assert_eq!(d8.element_order(d8.reflection(3).unwrap()), 2);
        assert_eq!(d8.element_order(d8.identity()), 1);
        // Lagrange: every element order divides |G|.
        for g in groups() {
            for a in g.elements() {
                assert_eq!(g.order() % g.element_order(a), 0);
            }
        }
    }

    #[test]
    fn subgroups_and_cosets() {
        let d4 = Group::dihedral(4).unwrap();
        let h = Subgroup::generated_by(d4, &[d4.reflection(0).unwrap()]);
        assert_eq!(h.order(), 2);
        let cosets = h.left_cosets();
        assert_eq!(cosets.len(), 4);
        let mut all: Vec<usize> = cosets.concat();
        all.sort_unstable();
        assert_eq!(all, (0..8).collect::<Vec<_>>());
        assert_eq!(Subgroup::generated_by(d4, &d4.generators()).order(), 8);
    }

    #[test]
    fn embeddings_are_homomorphisms() {
        let pairs = [
            ("c4", "c8"),
            ("c4", "d8"),
            ("d4", "d8"),
            ("c2", "d4"),
            ("c3", "c9"),
            ("d2", "d6"),
        ];
        for (s, p) in pairs {
            let (sub, parent): (Group, Group) = (s.parse().unwrap(), p.parse().unwrap());
            let emb = Embedding::new(sub, parent).unwrap();
            for a in sub.elements() {
                for b in sub.elements() {
                    assert_eq!(
                        emb.map(sub.compose(a, b)),
                        parent.compose(emb.map(a), emb.map(b))
                    );
                }
            }
            assert_eq!(emb.subgroup().order(), sub.order());
        }
        for (s, p) in [("c3", "c8"), ("d4", "c8"), ("d3", "d8")] {
            let err = Embedding::new(s.parse().unwrap(), p.parse().unwrap()).unwrap_err();
            assert!(err.to_string().contains("not a subgroup"), "{err}");
        }
    }

    #[test]
    fn parsing_group_names() {
        assert_eq!("d8".parse::<Group>().unwrap(), Group::dihedral(8).unwrap());
        assert_eq!("C4".parse::<Group>().unwrap(), Group::cyclic(4).unwrap());
        assert!("x4".parse::<Group>().is_err());
        assert!("c0".parse::<Group>().is_err());
        assert!("d".parse::<Group>().is_err());
        let d8 = Group::dihedral(8).unwrap();
        assert_eq!(serde_json::to_string(&d8).unwrap(), "\"D8\"");
        assert_eq!(serde_json::from_str::<Group>("\"d8\"").unwrap(), d8);
        let err = serde_json::from_str::<Group>("\"q8\"")
            .unwrap_err()
            .to_string();
        assert!(err.contains("expected a group name"), "{err}");
        assert_eq!(Group::dihedral(8).unwrap().to_string(), "D8");
    }
}
