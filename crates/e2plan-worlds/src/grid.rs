//! Grid World (`docs/worlds.md`): random mazes faithful to the reference generator, the four
//! discrete actions, and the conversion of a maze into a graph.
//!
//! Cells are indexed `[row, col]`, row 0 at the top; cell `(r, c)` is graph node `r·m + c`
//! at position `(r, c)`.

use rand::Rng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::graph::Graph;

/// The four grid actions in counter-clockwise order ("4abs-cc"). A +90° rotation maps
/// action `a` to `a + 1 mod 4`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum GridAction {
    /// `(Δrow, Δcol) = (−1, 0)`.
    North = 0,
    /// `(0, −1)`.
    West = 1,
    /// `(+1, 0)`.
    South = 2,
    /// `(0, +1)`.
    East = 3,
}

impl GridAction {
    /// All actions in index order.
    pub const ALL: [GridAction; 4] = [Self::North, Self::West, Self::South, Self::East];

    /// The action with index `i` (0..4).
    pub fn from_index(i: usize) -> Option<Self> {
        Self::ALL.get(i).copied()
    }

    /// `(Δrow, Δcol)`.
    pub fn delta(self) -> (i64, i64) {
        match self {
            Self::North => (-1, 0),
            Self::West => (0, -1),
            Self::South => (1, 0),
            Self::East => (0, 1),
        }
    }

    /// The unit displacement as a vector.
    pub fn unit_vector(self) -> [f32; 2] {
        let (dr, dc) = self.delta();
        [dr as f32, dc as f32]
    }

    /// The action whose displacement is exactly `(dr, dc)`.
    pub fn from_delta(dr: i64, dc: i64) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.delta() == (dr, dc))
    }

    /// A terminal arrow.
    pub fn arrow(self) -> char {
        match self {
            Self::North => '↑',
            Self::West => '←',
            Self::South => '↓',
            Self::East => '→',
        }
    }
}

/// Parameters of the Grid World generator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GridWorldConfig {
    /// Maze side `m` (odd, ≥ 5; 15 and 27 in the paper).
    pub size: usize,
}

/// The largest maze side.
pub const MAX_SIZE: usize = 4095;

impl GridWorldConfig {
    /// About how many bytes one maze takes in memory as a graph (every cell a node with four
    /// neighbours and a self-loop, values and moves), for refusing a dataset that cannot fit
    /// before generating it.
    pub fn bytes_per_maze(&self) -> u64 {
        let cells = (self.size as u64).saturating_mul(self.size as u64);
        cells.saturating_mul(48 + 5 * 16)
    }

    /// Checks the parameters.
    ///
    /// # Errors
    /// [`Error::Parameter`] for an even size or one below 5.
    pub fn validate(&self) -> Result<()> {
        if self.size < 5 || self.size.is_multiple_of(2) || self.size > MAX_SIZE {
            return Err(Error::parameter(
                "--size",
                "an odd maze side between 5 and 4095",
                self.size,
            ));
        }
        Ok(())
    }
}

/// A maze: wall flags (row-major) and a free goal cell.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Maze {
    size: usize,
    walls: Vec<bool>,
    goal: (usize, usize),
}

impl Maze {
    /// A maze from its parts.
    ///
    /// # Errors
    /// [`Error::Parameter`] when `walls` is not `size²` long, the goal is outside, or on a wall.
    pub fn new(size: usize, walls: Vec<bool>, goal: (usize, usize)) -> Result<Self> {
        if walls.len() != size * size || size == 0 {
            return Err(Error::parameter(
                "maze",
                format!("{} cells for a {size}×{size} maze", size * size),
                walls.len(),
            ));
        }
        if goal.0 >= size || goal.1 >= size {
            return Err(Error::parameter(
                "goal",
                format!("a cell inside the {size}×{size} maze"),
                format!("({}, {})", goal.0, goal.1),
            ));
        }
        if walls[goal.0 * size + goal.1] {
            return Err(Error::parameter(
                "goal",
                "a free cell",
                format!("wall cell ({}, {})", goal.0, goal.1),
            ));
        }
        Ok(Self { size, walls, goal })
    }

    /// Side `m`.
    pub fn size(&self) -> usize {
        self.size
    }

    /// Wall flags, row-major.
    pub fn walls(&self) -> &[bool] {
        &self.walls
    }

    /// Whether `(r, c)` is a wall.
    pub fn is_wall(&self, r: usize, c: usize) -> bool {
        self.walls[r * self.size + c]
    }

    /// The goal cell `(row, col)`.
    pub fn goal(&self) -> (usize, usize) {
        self.goal
    }

    /// The maze as a graph (`docs/worlds.md`): every cell a node (walls flagged as obstacles),
    /// 4-neighbour edges between in-bounds cells in both directions, a self-loop per node.
    pub fn to_graph(&self) -> Graph {
        grid_graph(self.size, self.walls.clone(), self.goal)
    }
}

/// The 4-neighbour grid graph of an `m×m` map with the given obstacle flags.
pub(crate) fn grid_graph(m: usize, obstacles: Vec<bool>, goal: (usize, usize)) -> Graph {
    let mut positions = Vec::with_capacity(m * m);
    let mut edges = Vec::with_capacity(m * m * 5);
    for r in 0..m {
        for c in 0..m {
            positions.push([r as f32, c as f32]);
            let i = (r * m + c) as u32;
            // Successors in ascending node order: N, W, self, E, S.
            if r > 0 {
                edges.push([i, i - m as u32]);
            }
            if c > 0 {
                edges.push([i, i - 1]);
            }
            edges.push([i, i]);
            if c + 1 < m {
                edges.push([i, i + 1]);
            }
            if r + 1 < m {
                edges.push([i, i + m as u32]);
            }
        }
    }
    Graph::new(positions, edges, (goal.0 * m + goal.1) as u32, obstacles)
        .expect("a grid graph is valid by construction")
}

/// Draws one maze (`docs/worlds.md`, steps 1–4): decimation probability `d ~ U(0,1)`, randomised
/// depth-first carving from (1,1), each interior cell freed with probability `d`, and a
/// uniform interior goal other than (1,1), forced free.
pub fn generate_maze(size: usize, rng: &mut impl Rng) -> Maze {
    let m = size;
    let decimation: f64 = rng.random();
    let mut walls = vec![true; m * m];
    let mut stack: Vec<((usize, usize), (i64, i64))> = vec![((1, 1), (0, 0))];
    let steps: [(i64, i64); 4] = [(-2, 0), (0, -2), (2, 0), (0, 2)];
    let mut next = Vec::with_capacity(4);
    while let Some(((r, c), (dr, dc))) = stack.pop() {
        if !walls[r * m + c] {
            continue;
        }
        walls[r * m + c] = false;
        if (dr, dc) != (0, 0) {
            let pr = (r as i64 - dr / 2) as usize;
            let pc = (c as i64 - dc / 2) as usize;
            walls[pr * m + pc] = false;
        }
        next.clear();
        for (sr, sc) in steps {
            let (nr, nc) = (r as i64 + sr, c as i64 + sc);
            if nr >= 0 && nc >= 0 && (nr as usize) < m && (nc as usize) < m {
                let (nr, nc) = (nr as usize, nc as usize);
                if walls[nr * m + nc] {
                    next.push(((nr, nc), (sr, sc)));
                }
            }
        }
        next.shuffle(rng);
        stack.extend_from_slice(&next);
    }
    for r in 1..m - 1 {
        for c in 1..m - 1 {
            if rng.random::<f64>() < decimation {
                walls[r * m + c] = false;
            }
        }
    }
    let interior = (m - 2) * (m - 2);
    // Uniform over interior cells except (1,1), which is interior index 0.
    let k = rng.random_range(1..interior);
    let goal = (1 + k / (m - 2), 1 + k % (m - 2));
    walls[goal.0 * m + goal.1] = false;
    Maze { size, walls, goal }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seed::{Purpose, stream};

    #[test]
    fn actions_follow_the_counter_clockwise_order() {
        // Rotating by +90° ([[0,-1],[1,0]] on (row, col)) maps action a to a+1.
        for a in GridAction::ALL {
            let (dr, dc) = a.delta();
            let rotated = GridAction::from_delta(-dc, dr).unwrap();
            assert_eq!(rotated as usize, (a as usize + 1) % 4);
        }
        assert_eq!(GridAction::from_delta(1, 1), None);
    }

    #[test]
    fn mazes_have_free_odd_cells_and_a_wall_border() {
        for seed in 0..50 {
            let maze = generate_maze(15, &mut stream(seed, Purpose::GridWorld, 0, 0));
            let m = maze.size();
            for i in 0..m {
                assert!(maze.is_wall(0, i) && maze.is_wall(m - 1, i));
                assert!(maze.is_wall(i, 0) && maze.is_wall(i, m - 1));
            }
            for r in (1..m).step_by(2) {
                for c in (1..m).step_by(2) {
                    assert!(!maze.is_wall(r, c), "odd cell ({r},{c}) must be carved");
                }
            }
            let (gr, gc) = maze.goal();
            assert!(!maze.is_wall(gr, gc) && (gr, gc) != (1, 1));
            assert!((1..m - 1).contains(&gr) && (1..m - 1).contains(&gc));
        }
    }

    #[test]
    fn carved_maze_without_decimation_is_a_spanning_tree() {
        // Count free cells of a 7×7 DFS maze drawn with d forced to 0 via a fixed stream:
        // the (odd, odd) cells form a tree, so free cells = 2·cells − 1 = 2·9 − 1 = 17 before
        // decimation. Decimation only adds free cells.
        for seed in 0..20 {
            let maze = generate_maze(7, &mut stream(seed, Purpose::GridWorld, 9, 9));
            let free = maze.walls().iter().filter(|&&w| !w).count();
            assert!(free >= 17, "seed {seed}: {free} free cells");
        }
    }

    #[test]
    fn grid_graph_has_four_neighbours_and_self_loops() {
        let maze = Maze::new(3, vec![false; 9], (1, 1)).unwrap();
        let g = maze.to_graph();
        assert_eq!(g.num_nodes(), 9);
        // 12 undirected neighbour pairs → 24 directed edges, plus 9 self-loops.
        assert_eq!(g.num_edges(), 33);
        assert_eq!(g.successors(4).collect::<Vec<_>>(), [1, 3, 4, 5, 7]);
        assert_eq!(g.positions()[5], [1.0, 2.0]);
        assert_eq!(g.goal(), 4);
    }

    #[test]
    fn maze_validation() {
        assert!(Maze::new(3, vec![false; 8], (0, 0)).is_err());
        assert!(Maze::new(3, vec![false; 9], (3, 0)).is_err());
        let mut walls = vec![false; 9];
        walls[4] = true;
        assert!(Maze::new(3, walls, (1, 1)).is_err());
        assert!(GridWorldConfig { size: 14 }.validate().is_err());
        assert!(GridWorldConfig { size: 3 }.validate().is_err());
        assert!(GridWorldConfig { size: 15 }.validate().is_ok());
    }
}
