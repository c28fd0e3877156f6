//! Symmetry for e2plan: the finite subgroups `C_N` and `D_N` of O(2), their real
//! representations, field types, and bases of equivariant linear maps.
//!
//! No tensors here: everything is exact small-matrix math, tested exhaustively, and the
//! deep-learning layers build on it.
//!
//! ```
//! use e2plan_symmetry::{Group, Representation, hom_basis};
//! let d8: Group = "d8".parse().unwrap();
//! let reg = Representation::regular(d8);
//! let std = Representation::standard(d8);
//! assert_eq!(hom_basis(&std, &reg).unwrap().len(), 2);
//! assert_eq!(hom_basis(&reg, &reg).unwrap().len(), 16);
//! ```

mod equivariant;
mod group;
mod representation;

pub use equivariant::{
    Basis, BasisBlock, FieldBasis, FieldRun, FieldType, conv_basis, grid_offset, hom_basis,
    regular_convolution_indices, solve_hom,
};
pub use group::{Element, Embedding, Group, Subgroup};
pub use representation::Representation;

/// Everything that can go wrong when building groups, representations and bases.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SymmetryError {
    /// A group could not be built (e.g. `N = 0` or an unknown name).
    #[error("invalid group: {0}")]
    InvalidGroup(String),
    /// An element asked for does not exist in the group.
    #[error("not in the group: {0}")]
    NotInGroup(String),
    /// A representation could not be built from the arguments.
    #[error("invalid representation: {0}")]
    InvalidRepresentation(String),
    /// Two objects that must share a group do not.
    #[error("expected a representation of {expected}, found one of {found}")]
    GroupMismatch {
        /// The group required.
        expected: Group,
        /// The group found.
        found: Group,
    },
    /// The requested embedding `H → G` does not exist.
    #[error(
        "{sub} is not a subgroup of {parent} (need K | N, and no dihedral group inside a cyclic one)"
    )]
    NotASubgroup {
        /// The would-be subgroup.
        sub: Group,
        /// The ambient group.
        parent: Group,
    },
}
