//! The paper's metric (`docs/worlds.md`): roll the policy out and count arrivals at the goal.
//!
//! At node `i` the agent turns its action into a vector `a` (a discrete action's unit
//! vector, or the predicted displacement) and moves to the successor `j ≠ i` minimising
//! `|(p_j − p_i) − a|` (ties: lowest index). If `j` is an obstacle it stays. Success means
//! reaching the goal within the budget (`2·N` moves). Policies are memoryless, so a stay or
//! a revisited node means the agent can never arrive; the rollout stops there.
//!
//! Reported: success from one seeded random start per graph (the paper's number), success
//! pooled over all valid starts (lower variance), SPL over the random starts, and action
//! agreement (the policy's chosen successor lies on a shortest path).

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::grid::GridAction;
use crate::sample::Sample;
use crate::seed::{Purpose, stream};

/// A policy's output on every node of one graph.
#[derive(Clone, Debug, PartialEq)]
pub enum ActionField {
    /// One of the 4 grid actions per node (`None`: no move, the agent stays).
    Discrete(Vec<Option<GridAction>>),
    /// A displacement per node (`None` or non-finite: the agent stays).
    Continuous(Vec<Option<[f32; 2]>>),
}

impl ActionField {
    /// Argmax of 4 logits per node (ties: lowest action index; NaN logits are skipped).
    ///
    /// # Shapes
    /// - logits: `[num_nodes · 4]`, row-major `[num_nodes, 4]` in the 4abs-cc order
    ///
    /// # Errors
    /// [`Error::Mismatch`] when the length is not a multiple of 4.
    pub fn from_logits(logits: &[f32]) -> Result<Self> {
        if !logits.len().is_multiple_of(4) {
            return Err(Error::Mismatch(format!(
                "expected 4 logits per node, found {} values",
                logits.len()
            )));
        }
        let actions = logits
            .chunks_exact(4)
            .map(|row| {
                let mut best: Option<(usize, f32)> = None;
                for (a, &v) in row.iter().enumerate() {
                    if !v.is_nan() && best.is_none_or(|(_, b)| v > b) {
                        best = Some((a, v));
                    }
                }
                best.and_then(|(a, _)| GridAction::from_index(a))
            })
            .collect();
        Ok(Self::Discrete(actions))
    }

    /// The expert's own labels as a continuous field.
    pub fn expert_continuous(sample: &Sample) -> Self {
        Self::Continuous(
            (0..sample.graph().num_nodes())
                .map(|i| sample.label(i))
                .collect(),
        )
    }

    /// The expert's own labels as discrete grid actions (for grid graphs).
    pub fn expert_discrete(sample: &Sample) -> Self {
        Self::Discrete(
            (0..sample.graph().num_nodes())
                .map(|i| sample.grid_action(i))
                .collect(),
        )
    }

    /// Number of nodes covered.
    pub fn len(&self) -> usize {
        match self {
            Self::Discrete(a) => a.len(),
            Self::Continuous(a) => a.len(),
        }
    }

    /// Whether the field covers no node.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The action vector at node `i`, if it has a usable one.
    pub fn vector(&self, i: usize) -> Option<[f32; 2]> {
        match self {
            Self::Discrete(a) => a[i].map(GridAction::unit_vector),
            Self::Continuous(a) => a[i].filter(|v| v[0].is_finite() && v[1].is_finite()),
        }
    }
}

/// The move budget of a rollout.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Budget {
    /// `2·N` moves (graphs and grids).
    #[default]
    TwiceNodes,
    /// `2·d*` moves, `d*` the optimal distance from the start (visual grid tasks).
    TwiceOptimal,
}

/// The node the agent occupies after one move from `i` with action vector `a`.
pub fn step(graph: &Graph, i: usize, a: Option<[f32; 2]>) -> usize {
    let Some(a) = a else { return i };
    let mut best: Option<(usize, f32)> = None;
    for j in graph.successors(i) {
        if j == i {
            continue;
        }
        let d = graph.displacement(i, j);
        let (ex, ey) = (d[0] - a[0], d[1] - a[1]);
        let err = ex * ex + ey * ey;
        if best.is_none_or(|(_, b)| err < b) {
            best = Some((j, err));
        }
    }
    match best {
        Some((j, _)) if !graph.is_obstacle(j) => j,
        _ => i,
    }
}

/// The outcome of one rollout.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rollout {
    /// Whether the goal was reached within the budget.
    pub reached: bool,
    /// Moves taken (until arrival, a stay, a loop, or the budget).
    pub moves: usize,
    /// Euclidean length travelled.
    pub path_length: f64,
}

fn budget_moves(sample: &Sample, start: usize, budget: Budget) -> usize {
    match budget {
        Budget::TwiceNodes => 2 * sample.graph().num_nodes(),
        Budget::TwiceOptimal => (2.0 * sample.distance(start).unwrap_or(0.0)).ceil() as usize,
    }
}

/// Rolls the policy out from `start`.
pub fn rollout(sample: &Sample, actions: &ActionField, start: usize, budget: Budget) -> Rollout {
    let arrival = Arrival::new(sample, 0.0);
    rollout_to(sample, actions, start, budget, &arrival)
}

/// Where a rollout succeeds: the goal, or (a success radius `r > 0`, the semantic task) any
/// node whose path length to the goal is at most `r`.
struct Arrival {
    inside: Vec<bool>,
    /// Per node, the shortest path length into the set (for SPL).
    distance: Vec<Option<f64>>,
}

impl Arrival {
    fn new(sample: &Sample, radius: f64) -> Self {
        let g = sample.graph();
        let n = g.num_nodes();
        if radius <= 0.0 {
            let mut inside = vec![false; n];
            inside[g.goal()] = true;
            return Self {
                inside,
                distance: (0..n).map(|i| sample.distance(i)).collect(),
            };
        }
        let inside: Vec<bool> = (0..n)
            .map(|i| sample.distance(i).is_some_and(|d| d <= radius))
            .collect();
        // Dijkstra from the whole set over the reversed moves.
        let mut predecessors = vec![Vec::new(); n];
        for i in 0..n {
            for j in g.successors(i) {
                if j != i && !g.is_obstacle(j) {
                    predecessors[j].push(i);
                }
            }
        }
        let mut distance: Vec<Option<f64>> = inside.iter().map(|&a| a.then_some(0.0)).collect();
        let mut heap: std::collections::BinaryHeap<(std::cmp::Reverse<u64>, usize)> = (0..n)
            .filter(|&i| inside[i])
            .map(|i| (std::cmp::Reverse(0), i))
            .collect();
        while let Some((std::cmp::Reverse(bits), j)) = heap.pop() {
            let dj = f64::from_bits(bits);
            if distance[j].is_some_and(|d| d < dj) {
                continue;
            }
            for &i in &predecessors[j] {
                let via = dj + g.edge_length(i, j);
                if distance[i].is_none_or(|d| via < d) {
                    distance[i] = Some(via);
                    heap.push((std::cmp::Reverse(via.to_bits()), i));
                }
            }
        }
        Self { inside, distance }
    }
}

fn rollout_to(
    sample: &Sample,
    actions: &ActionField,
    start: usize,
    budget: Budget,
    arrival: &Arrival,
) -> Rollout {
    let graph = sample.graph();
    let limit = budget_moves(sample, start, budget);
    let mut visited = vec![false; graph.num_nodes()];
    let (mut at, mut moves, mut length) = (start, 0, 0.0);
    visited[at] = true;
    while !arrival.inside[at] && moves < limit {
        let to = step(graph, at, actions.vector(at));
        if visited[to] {
            break; // a stay or a loop: a memoryless policy never gets out
        }
        length += graph.edge_length(at, to);
        visited[to] = true;
        at = to;
        moves += 1;
    }
    Rollout {
        reached: arrival.inside[at],
        moves,
        path_length: length,
    }
}

/// Moves into the arrival set from every node under the policy's successor map (`None`:
/// never).
fn hitting_times(graph: &Graph, actions: &ActionField, arrival: &Arrival) -> Vec<Option<usize>> {
    let n = graph.num_nodes();
    let succ: Vec<usize> = (0..n).map(|i| step(graph, i, actions.vector(i))).collect();
    // 0 = unknown, 1 = on the current walk, 2 = done.
    let mut state = vec![0u8; n];
    let mut time: Vec<Option<usize>> = vec![None; n];
    for i in (0..n).filter(|&i| arrival.inside[i]) {
        state[i] = 2;
        time[i] = Some(0);
    }
    let mut walk = Vec::new();
    for s in 0..n {
        walk.clear();
        let mut at = s;
        while state[at] == 0 {
            state[at] = 1;
            walk.push(at);
            at = succ[at];
        }
        // `at` is finished (2) or on this walk (1: a cycle or a stay, never arrives).
        let mut t = if state[at] == 2 { time[at] } else { None };
        for &w in walk.iter().rev() {
            t = t.map(|x| x + 1);
            time[w] = t;
            state[w] = 2;
        }
    }
    time
}

/// Whether the policy's move at `i` goes to a successor on a shortest path.
fn agrees(sample: &Sample, actions: &ActionField, i: usize) -> bool {
    let graph = sample.graph();
    let j = step(graph, i, actions.vector(i));
    if j == i {
        return false;
    }
    match (sample.distance(i), sample.distance(j)) {
        (Some(di), Some(dj)) => {
            let via = graph.edge_length(i, j) + dj;
            (via - di).abs() <= 1e-4 * di.max(1.0)
        }
        _ => false,
    }
}

/// The metrics over a set of graphs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Graphs scored (those with at least one valid start).
    pub graphs: usize,
    /// Graphs skipped because no free node can reach the goal.
    pub graphs_without_start: usize,
    /// Fraction of graphs whose seeded random start reaches the goal (the paper's metric).
    pub success_rate: f64,
    /// Fraction of all valid starts, pooled over graphs, that reach the goal.
    pub success_rate_all_starts: f64,
    /// Number of valid starts pooled.
    pub starts: usize,
    /// Success weighted by path length `l*/max(l, l*)`, over the random starts.
    pub spl: f64,
    /// Fraction of labelled nodes whose chosen move lies on a shortest path.
    pub action_agreement: f64,
    /// Labelled nodes counted for agreement.
    pub labelled_nodes: usize,
}

/// Scores one action field per sample. Random starts come from `seed` (one stream per
/// graph index, so the result does not depend on evaluation order).
///
/// # Errors
/// [`Error::Mismatch`] when the counts of samples and fields, or of nodes, differ.
pub fn evaluate(
    samples: &[Sample],
    actions: &[ActionField],
    seed: u64,
    budget: Budget,
) -> Result<EvalReport> {
    evaluate_within(samples, actions, seed, budget, 0.0)
}

/// [`evaluate`] with a success radius: a rollout succeeds on entering any node whose path
/// length to the goal is at most `radius` (the semantic task's 1.0; 0 = the goal alone, the
/// paper's metric elsewhere). Starts are the valid starts outside that set; SPL's optimal
/// length is the shortest path into the set.
///
/// # Errors
/// As [`evaluate`].
pub fn evaluate_within(
    samples: &[Sample],
    actions: &[ActionField],
    seed: u64,
    budget: Budget,
    radius: f64,
) -> Result<EvalReport> {
    if samples.len() != actions.len() {
        return Err(Error::Mismatch(format!(
            "expected one action field per graph ({}), found {}",
            samples.len(),
            actions.len()
        )));
    }
    let mut r = EvalReport {
        graphs: 0,
        graphs_without_start: 0,
        success_rate: 0.0,
        success_rate_all_starts: 0.0,
        starts: 0,
        spl: 0.0,
        action_agreement: 0.0,
        labelled_nodes: 0,
    };
    let (mut successes, mut all_successes, mut agree) = (0usize, 0usize, 0usize);
    for (index, (sample, field)) in samples.iter().zip(actions).enumerate() {
        let n = sample.graph().num_nodes();
        if field.len() != n {
            return Err(Error::Mismatch(format!(
                "graph {index}: expected an action for each of its {n} nodes, found {}",
                field.len()
            )));
        }
        let arrival = Arrival::new(sample, radius);
        let mut starts = sample.valid_starts();
        r.labelled_nodes += starts.len();
        agree += starts.iter().filter(|&&i| agrees(sample, field, i)).count();
        starts.retain(|&i| !arrival.inside[i]);
        if starts.is_empty() {
            r.graphs_without_start += 1;
            continue;
        }
        r.graphs += 1;
        let mut rng = stream(seed, Purpose::RolloutStart, index as u64, 0);
        let start = starts[rng.random_range(0..starts.len())];
        let out = rollout_to(sample, field, start, budget, &arrival);
        if out.reached {
            successes += 1;
            let best = arrival.distance[start].unwrap_or(0.0);
            r.spl += best / out.path_length.max(best);
        }
        let times = hitting_times(sample.graph(), field, &arrival);
        r.starts += starts.len();
        all_successes += starts
            .iter()
            .filter(|&&s| times[s].is_some_and(|t| t <= budget_moves(sample, s, budget)))
            .count();
    }
    let frac = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    r.success_rate = frac(successes, r.graphs);
    r.success_rate_all_starts = frac(all_successes, r.starts);
    r.spl = if r.graphs == 0 {
        0.0
    } else {
        r.spl / r.graphs as f64
    };
    r.action_agreement = frac(agree, r.labelled_nodes);
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::{ObstacleRule, solve};
    use crate::grid::Maze;

    fn corridor() -> Sample {
        // A 3×3 open grid with the goal at the top-left corner.
        let maze = Maze::new(3, vec![false; 9], (0, 0)).unwrap();
        let g = maze.to_graph();
        let s = solve(
            &g,
            ObstacleRule::Symmetric,
            &mut stream(0, Purpose::Import, 0, 0),
        );
        Sample::from_expert(g, &s, -9.0)
    }

    #[test]
    fn a_success_radius_counts_arrival_near_the_goal() {
        // Goal (0,0). A policy that walks South from (0,2) to (2,2), never to the goal.
        let s = corridor();
        let mut moves = vec![None; 9];
        moves[2] = Some(GridAction::South); // (0,2) → (1,2)
        moves[5] = Some(GridAction::South); // (1,2) → (2,2)
        let field = ActionField::Discrete(moves);
        let one = std::slice::from_ref(&s);
        let fields = [field];
        let strict = evaluate(one, &fields, 0, Budget::TwiceNodes).unwrap();
        assert_eq!(
            strict,
            evaluate_within(one, &fields, 0, Budget::TwiceNodes, 0.0).unwrap()
        );
        assert_eq!(strict.success_rate_all_starts, 0.0);
        // Within 3.5 of the goal: everything but (2,2), at 4, the one start; it stays.
        let r = evaluate_within(one, &fields, 0, Budget::TwiceNodes, 3.5).unwrap();
        assert_eq!((r.starts, r.success_rate_all_starts), (1, 0.0));
        // Within 1.5: the goal, (0,1) and (1,0); six starts. Going West from (0,2) arrives at
        // (0,1) in one move, the shortest path into the set; the others stay.
        let r = evaluate_within(one, &[fields_west()], 0, Budget::TwiceNodes, 1.5).unwrap();
        assert_eq!(r.starts, 6);
        assert!((r.success_rate_all_starts - 1.0 / 6.0).abs() < 1e-12);
        let arrival = Arrival::new(&s, 1.5);
        let from_corner = rollout_to(&s, &fields_west(), 2, Budget::TwiceNodes, &arrival);
        assert!(from_corner.reached);
        assert_eq!(from_corner.moves, 1);
        assert_eq!(arrival.distance[2], Some(1.0));
        assert_eq!(arrival.distance[8], Some(3.0));
    }

    fn fields_west() -> ActionField {
        let mut west = vec![None; 9];
        west[2] = Some(GridAction::West);
        ActionField::Discrete(west)
    }

    #[test]
    fn expert_labels_score_perfectly() {
        let s = corridor();
        for field in [
            ActionField::expert_continuous(&s),
            ActionField::expert_discrete(&s),
        ] {
            let r = evaluate(std::slice::from_ref(&s), &[field], 0, Budget::TwiceNodes).unwrap();
            assert_eq!(r.success_rate, 1.0);
            assert_eq!(r.success_rate_all_starts, 1.0);
            assert_eq!(r.starts, 8);
            assert!((r.spl - 1.0).abs() < 1e-12);
            assert_eq!(r.action_agreement, 1.0);
        }
    }

    #[test]
    fn a_policy_that_always_goes_south_fails_where_it_must() {
        // Goal (0,0). Always South: agents sink to row 2, which has no South successor; there
        // nearest displacement is West or East (tie → lower index), and (2,0) ↔ (2,1) loop.
        let s = corridor();
        let field = ActionField::Discrete(vec![Some(GridAction::South); 9]);
        let r = evaluate(std::slice::from_ref(&s), &[field], 0, Budget::TwiceNodes).unwrap();
        assert_eq!(r.success_rate, 0.0);
        assert_eq!(r.success_rate_all_starts, 0.0);
        // Only (2,1) and (2,2), which move West, choose a shortest-path move: 2 of 8.
        assert_eq!(r.action_agreement, 0.25);
        // Always North then West: North reaches row 0, then at row 0 North has no successor
        // in that direction: nearest displacement to (-1,0) among W/E/S is W or E (tie → lower
        // index = West). So every start reaches (0,0).
        let field = ActionField::Discrete(vec![Some(GridAction::North); 9]);
        let r = evaluate(std::slice::from_ref(&s), &[field], 0, Budget::TwiceNodes).unwrap();
        assert_eq!(r.success_rate_all_starts, 1.0);
        // Agreement: North is optimal everywhere except row 0 where West is chosen (optimal too).
        assert_eq!(r.action_agreement, 1.0);
        // SPL is 1 since every path is shortest.
        assert!((r.spl - 1.0).abs() < 1e-12);
    }

    #[test]
    fn obstacles_make_the_agent_stay() {
        let mut walls = vec![false; 9];
        walls[1] = true; // (0,1)
        let maze = Maze::new(3, walls, (0, 2)).unwrap();
        let g = maze.to_graph();
        // At (0,0), moving East hits the wall (0,1): the agent stays.
        assert_eq!(step(&g, 0, Some([0.0, 1.0])), 0);
        assert_eq!(step(&g, 0, Some([1.0, 0.0])), 3);
        assert_eq!(step(&g, 0, None), 0);
        // A zero vector ties East and South; the lower index (0,1) wins, a wall: stay.
        assert_eq!(step(&g, 0, Some([0.0, 0.0])), 0);
    }

    #[test]
    fn a_rollout_that_ignores_walls_walks_through_them_and_the_default_does_not() {
        let mut walls = vec![false; 9];
        walls[1] = true; // (0,1), between the start (0,0) and the goal (0,2)
        let maze = Maze::new(3, walls, (0, 2)).unwrap();
        let g = maze.to_graph();
        let sol = solve(
            &g,
            ObstacleRule::Symmetric,
            &mut crate::seed::stream(0, crate::seed::Purpose::Batching, 0, 0),
        );
        let s = Sample::from_expert(g, &sol, -9.0);
        // East everywhere: through the wall at (0,1) to the goal at (0,2).
        let east = ActionField::Discrete(vec![Some(GridAction::East); 9]);
        let start = 0;
        assert!(s.valid_starts().contains(&start));
        assert!(!rollout(&s, &east, start, Budget::TwiceNodes).reached);
        let open = s.with_walls_ignored();
        assert!(rollout(&open, &east, start, Budget::TwiceNodes).reached);
        assert_eq!(open.valid_starts(), s.valid_starts());
        assert_eq!(open.distance(start), s.distance(start));
    }

    #[test]
    fn logits_argmax_and_shape_errors() {
        let f = ActionField::from_logits(&[
            0.0,
            2.0,
            1.0,
            -1.0,
            f32::NAN,
            f32::NAN,
            f32::NAN,
            f32::NAN,
        ])
        .unwrap();
        assert_eq!(f, ActionField::Discrete(vec![Some(GridAction::West), None]));
        assert!(ActionField::from_logits(&[0.0; 5]).is_err());
        let s = corridor();
        let bad = ActionField::Discrete(vec![None; 4]);
        assert!(evaluate(std::slice::from_ref(&s), &[bad], 0, Budget::TwiceNodes).is_err());
        assert!(evaluate(std::slice::from_ref(&s), &[], 0, Budget::TwiceNodes).is_err());
    }

    #[test]
    fn twice_optimal_budget_counts_moves() {
        let s = corridor();
        // A detour policy: from (2,2) go West to (2,1), (2,0), then North twice: 4 moves = d*.
        let field = ActionField::Discrete(vec![
            None,
            Some(GridAction::West),
            Some(GridAction::West),
            Some(GridAction::North),
            Some(GridAction::West),
            Some(GridAction::West),
            Some(GridAction::North),
            Some(GridAction::West),
            Some(GridAction::West),
        ]);
        let out = rollout(&s, &field, 8, Budget::TwiceOptimal);
        assert!(out.reached);
        assert_eq!(out.moves, 4);
        assert!((out.path_length - 4.0).abs() < 1e-12);
    }
}
