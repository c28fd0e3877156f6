//! Compiles the repository's `experiments/*.toml` into the harness, and records the commit
//! the program is built from.

use std::path::{Path, PathBuf};
use std::process::Command;

fn main() {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    let root = manifest.join("../..");
    let experiments = root.join("experiments");
    println!("cargo:rerun-if-changed={}", experiments.display());

    let mut files: Vec<PathBuf> = std::fs::read_dir(&experiments)
        .expect("the repository's experiments/ folder")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .filter(|p| p.file_stem().is_some_and(|s| s != "paper"))
        .collect();
    files.sort();
    let mut list = String::from("&[\n");
    for f in &files {
        let name = f.file_stem().and_then(|s| s.to_str()).expect("UTF-8 names");
        let path = f.canonicalize().expect("a readable file");
        list.push_str(&format!(
            "    ({name:?}, include_str!({:?})),\n",
            path.display().to_string()
        ));
    }
    list.push(']');
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets it"));
    std::fs::write(out.join("experiments.rs"), list).expect("OUT_DIR is writable");

    // The commit: rebuilt when HEAD moves, the index changes, or any source changes (for the
    // `-dirty` mark).
    let git = root.join(".git");
    for watched in [git.join("HEAD"), git.join("index"), root.join("crates")] {
        println!("cargo:rerun-if-changed={}", watched.display());
    }
    if let Some(reference) = std::fs::read_to_string(git.join("HEAD"))
        .ok()
        .and_then(|h| h.strip_prefix("ref: ").map(|r| r.trim().to_owned()))
    {
        println!("cargo:rerun-if-changed={}", git.join(reference).display());
    }
    println!("cargo:rustc-env=E2PLAN_COMMIT={}", commit(&root));
}

fn commit(root: &Path) -> String {
    Command::new("git")
        .args([
            "describe",
            "--always",
            "--dirty",
            "--abbrev=7",
            "--exclude=*",
        ])
        .current_dir(root)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".into())
}
