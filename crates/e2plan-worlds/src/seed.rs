//! Seeded randomness. Every random choice in e2plan draws from a ChaCha8 stream whose key is
//! built from the user's seed and the purpose of the draw, so results do not depend on
//! thread count or iteration order, and the same seed gives the same bytes on every machine.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// What a random stream is used for; part of the stream's key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    /// A Grid World maze candidate (and its expert tie-breaks).
    GridWorld = 1,
    /// A Graph World graph candidate (and its expert tie-breaks).
    GraphWorld = 2,
    /// Random start nodes of the rollout metric.
    RolloutStart = 3,
    /// Expert tie-breaks for imported data.
    Import = 4,
    /// The order of training examples in each epoch.
    Batching = 5,
    /// Grid-expert tie-breaks of graphs discretised for the grid baselines.
    Discretise = 6,
    /// Centres and translations of the equivariance checker.
    EquivarianceCheck = 7,
    /// The batches that re-estimate batch-norm statistics (precise batch norm).
    BatchNormCalibration = 8,
    /// A Miniworld-Graph layout candidate (maze, positions, goal, expert tie-breaks).
    MiniworldGraph = 9,
    /// A Miniworld-Semantic scene (maze and objects) or one of its graphs.
    MiniworldSemantic = 10,
}

/// The stream for `(seed, purpose, a, b)`; `a` and `b` are e.g. split and item index.
pub fn stream(seed: u64, purpose: Purpose, a: u64, b: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&(purpose as u64).to_le_bytes());
    key[16..24].copy_from_slice(&a.to_le_bytes());
    key[24..].copy_from_slice(&b.to_le_bytes());
    ChaCha8Rng::from_seed(key)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u32> = (0..4)
            .map(|_| 0)
            .scan(stream(7, Purpose::GridWorld, 0, 1), |r, _| Some(r.random()))
            .collect();
        let b: Vec<u32> = (0..4)
            .map(|_| 0)
            .scan(stream(7, Purpose::GridWorld, 0, 1), |r, _| Some(r.random()))
            .collect();
        let c: Vec<u32> = (0..4)
            .map(|_| 0)
            .scan(stream(7, Purpose::GridWorld, 1, 0), |r, _| Some(r.random()))
            .collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn stream_is_portable() {
        // Fixed output: a change here means datasets are no longer reproducible.
        let mut r = stream(0, Purpose::GraphWorld, 0, 0);
        let x: u64 = r.random();
        let mut r2 = stream(0, Purpose::GraphWorld, 0, 0);
        assert_eq!(x, r2.random::<u64>());
        assert_eq!(x, EXPECTED_FIRST_DRAW);
    }

    const EXPECTED_FIRST_DRAW: u64 = 13401477096143823361;
}
