//! One file per command. Each holds its arguments (clap) and a `run` that calls the library,
//! shows progress and prints the result; the work itself is in the library crates.

pub mod bench;
pub mod check;
pub mod demo;
pub mod eval;
pub mod export_graph;
pub mod generate;
pub mod import;
pub mod inspect;
pub mod plan;
pub mod render;
pub mod repro;
pub mod train;
