//! Dataset generation speed: `cargo bench -p e2plan-worlds --bench generate`.
//!
//! - 10 000 Grid World mazes 15×15 with expert labels (deduplication and rejection included)
//! - 10 000 Graph World graphs of 128 nodes with expert labels
//! - one Graph World graph of 100 000 nodes with expert labels

use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use e2plan_worlds::generate::{graph_world, graph_world_sample, grid_world};
use e2plan_worlds::{GraphWorldConfig, GridWorldConfig, SplitName, SplitSizes};

fn generation(c: &mut Criterion) {
    let mut group = c.benchmark_group("generate");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(20));
    let ten_k = SplitSizes {
        train: 10_000,
        val: 0,
        test: 0,
    };
    group.bench_function("grid_world_15x15_10k", |b| {
        b.iter(|| grid_world(&GridWorldConfig { size: 15 }, ten_k, 0, &|_| {}).unwrap())
    });
    group.bench_function("graph_world_128_10k", |b| {
        b.iter(|| graph_world(&GraphWorldConfig::default(), ten_k, 0, &|_| {}).unwrap())
    });
    let big = GraphWorldConfig {
        nodes: 100_000,
        ..Default::default()
    };
    group.bench_function("graph_world_100k_nodes_1", |b| {
        b.iter(|| graph_world_sample(&big, 0, SplitName::Test, 0).unwrap())
    });
    group.finish();
}

criterion_group!(benches, generation);
criterion_main!(benches);
