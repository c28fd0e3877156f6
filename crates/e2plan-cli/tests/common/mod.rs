//! What the CLI test binaries share: running the program and checking how it answers, and
//! the datasets most tests start from.
#![allow(dead_code)] // each test binary uses its own part

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn e2plan(args: &[&str], dir: &Path) -> Output {
    e2plan_with_env(args, dir, &[])
}

pub fn e2plan_with_env(args: &[&str], dir: &Path, env: &[(&str, &str)]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_e2plan"))
        .args(args)
        .envs(env.iter().copied())
        .current_dir(dir)
        .output()
        .expect("e2plan runs")
}

pub fn ok(args: &[&str], dir: &Path) -> String {
    ok_with_env(args, dir, &[])
}

pub fn ok_with_env(args: &[&str], dir: &Path, env: &[(&str, &str)]) -> String {
    let out = e2plan_with_env(args, dir, env);
    assert!(
        out.status.success(),
        "e2plan {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Runs a command that must fail with one line on stderr containing every needle.
pub fn fails(args: &[&str], dir: &Path, needles: &[&str]) {
    let out = e2plan(args, dir);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "e2plan {args:?} should fail");
    assert!(!err.contains("panicked"), "e2plan {args:?} panicked: {err}");
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "e2plan {args:?}: expected one line, got:\n{err}"
    );
    for n in needles {
        assert!(
            err.contains(n),
            "e2plan {args:?}: '{n}' missing from: {err}"
        );
    }
}

/// `e2plan generate graph-world` with 64 nodes and 4 / 2 / 6 graphs, plus `extra` flags.
pub fn small_graph_world<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = vec![
        "generate",
        "graph-world",
        "--nodes",
        "64",
        "--train",
        "4",
        "--val",
        "2",
        "--test",
        "6",
    ];
    a.extend_from_slice(extra);
    a
}

pub struct Fixture {
    dir: tempfile::TempDir,
}

impl Fixture {
    pub fn new() -> Self {
        let f = Self {
            dir: tempfile::tempdir().unwrap(),
        };
        ok(&small_graph_world(&["--out", "g.npz"]), f.path());
        ok(
            &[
                "generate",
                "grid-world",
                "--size",
                "11",
                "--train",
                "8",
                "--val",
                "3",
                "--test",
                "3",
                "--out",
                "m.npz",
            ],
            f.path(),
        );
        f
    }
    pub fn path(&self) -> &Path {
        self.dir.path()
    }
    pub fn file(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }
    pub fn write(&self, name: &str, text: &str) {
        std::fs::write(self.file(name), text).unwrap();
    }
}

/// A 24-node Graph World dataset (16 / 8 / 8 graphs) for training runs, `tiny.npz`.
pub fn tiny_training_data(f: &Fixture) {
    ok(
        &[
            "generate",
            "graph-world",
            "--nodes",
            "24",
            "--k",
            "6",
            "--extent",
            "6",
            "--train",
            "16",
            "--val",
            "8",
            "--test",
            "8",
            "--out",
            "tiny.npz",
        ],
        f.path(),
    );
}
