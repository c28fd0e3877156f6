//! `e2plan repro` end to end at the smoke budget (`docs/reproduce.md`): the table and its
//! files, a second invocation that redoes nothing, runs killed mid-training that resume to the
//! same numbers, and the refusals of experiments and run directories that do not fit.

mod common;

use std::path::Path;

use common::{e2plan, e2plan_with_env, fails, ok};

const SMOKE: [&str; 4] = ["repro", "table1-graph128", "--budget", "smoke"];

fn repro(out: &str, dir: &Path) -> String {
    let mut args = SMOKE.to_vec();
    args.extend(["--out", out]);
    ok(&args, dir)
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The figures of `results.csv` that do not depend on when and how fast a run was made.
fn figures(out: &Path) -> Vec<Vec<String>> {
    let text = read(&out.join("results.csv"));
    let mut rows = csv_rows(&text);
    let header = rows.remove(0);
    let keep: Vec<usize> = header
        .iter()
        .enumerate()
        .filter(|(_, h)| !matches!(h.as_str(), "wall_seconds" | "finished"))
        .map(|(i, _)| i)
        .collect();
    rows.iter()
        .map(|r| keep.iter().map(|&i| r[i].clone()).collect())
        .collect()
}

/// A csv reader for the harness's own file (quoted fields may hold commas).
fn csv_rows(text: &str) -> Vec<Vec<String>> {
    text.lines()
        .map(|line| {
            let (mut fields, mut field, mut quoted) = (Vec::new(), String::new(), false);
            for c in line.chars() {
                match c {
                    '"' => quoted = !quoted,
                    ',' if !quoted => fields.push(std::mem::take(&mut field)),
                    _ => field.push(c),
                }
            }
            fields.push(field);
            fields
        })
        .collect()
}

#[test]
fn the_smoke_table_is_written_redone_never_and_resumed_to_the_same_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();

    // The whole pipeline: a dataset, two runs, their evaluations, the table and pictures.
    let first = repro("a", d);
    assert!(
        first.contains("generating data/graph-world-128-k10-s15-symmetric-seed0-64-16-16.npz"),
        "{first}"
    );
    assert!(first.contains("2 of 2 cells scored"), "{first}");
    let rows = figures(&d.join("a"));
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert_eq!(rows[0][1], "VIN");
    assert_eq!(rows[1][1], "MP-VIN R²");
    // Each finished run is announced with the number its table row holds.
    for row in &rows {
        let success: f64 = row[7].parse().unwrap();
        let line = format!("test success {success:.2} % (eval-");
        assert!(first.contains(&line), "`{line}` missing from:\n{first}");
    }
    // Each row's loss change is its last epoch's loss against its first (2 epochs: q = 1),
    // from the run's own metrics.
    let table = csv_rows(&read(&d.join("a/results.csv")));
    let column = |name: &str| table[0].iter().position(|h| h == name).unwrap();
    for row in &table[1..] {
        let metrics = read(&d.join("a").join(&row[column("run")]).join("metrics.csv"));
        let losses: Vec<f64> = metrics
            .lines()
            .skip(1)
            .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
            .collect();
        let change: f64 = row[column("loss_change")].parse().unwrap();
        let expected = 100.0 * (losses[1] - losses[0]) / losses[0];
        assert!((change - expected).abs() < 1e-4, "{change} vs {expected}");
        let last: f64 = row[column("final_loss")].parse().unwrap();
        assert!((last - losses[1]).abs() < 1e-6);
    }
    let md = read(&d.join("a/results.md"));
    // The sentence under the table names exactly the methods whose every seed still learned.
    let learning: Vec<&str> = table[1..]
        .iter()
        .filter(|r| r[column("loss_change")].parse::<f64>().unwrap() < -1.0)
        .map(|r| r[column("method")].as_str())
        .collect();
    match learning.as_slice() {
        [] => assert!(!md.contains("Still learning"), "{md}"),
        names => assert!(
            md.contains(&format!(
                "**Still learning when the budget ended** (a fall of more than 1 % in every seed): {}.",
                names.join("; ")
            )),
            "{names:?} in:\n{md}"
        ),
    }
    // ... and the seeds whose loss rose by more than 10 %, each with its change.
    for r in &table[1..] {
        let change: f64 = r[column("loss_change")].parse().unwrap();
        let named = format!(
            "{} seed {} ({change:+.1} %)",
            r[column("method")],
            r[column("seed")]
        );
        assert_eq!(md.contains(&named), change > 10.0, "`{named}` in:\n{md}");
    }
    for needle in [
        "## Table I, Graph World 128 nodes (symmetric obstacle rule)",
        "`e2plan repro table1-graph128 --budget smoke --out a`",
        "| MP-VIN R² | ",
        "70.24 ± 2.69",
        "| *the expert's own labels (ceiling)* | 100.00 |",
        "**Budget smoke:** the cpu preset, 2 epochs (4 steps), 64/16/16",
        "| best epoch | training loss, last ¼ of the epochs | wall time per run |",
        "\"Training loss, last ¼\" is how the training loss moved",
    ] {
        assert!(md.contains(needle), "`{needle}` missing from:\n{md}");
    }
    let picture = d.join("a/pictures/table1-graph128-smoke-graph-world-128-curves.png");
    assert_eq!(&std::fs::read(picture).unwrap()[1..4], b"PNG");
    let run = d.join("a/runs/graph-world-128-k10-s15-symmetric-seed0-64-16-16/mp-vin-r2-cpu-e2-s0");
    let provenance: serde_json::Value =
        serde_json::from_str(&read(&run.join("repro.json"))).unwrap();
    assert_eq!(provenance["attempts"].as_array().unwrap().len(), 1);
    assert!(provenance["attempts"][0]["finished"].is_string());

    // Nothing is redone: no run starts, and the table is the same to the byte.
    let csv = read(&d.join("a/results.csv"));
    let again = repro("a", d);
    assert!(
        !again.contains("started") && !again.contains("generating"),
        "{again}"
    );
    assert_eq!(read(&d.join("a/results.csv")), csv);

    // --dry-run says what is done and what a fresh directory would need, and writes nothing.
    let dry = |out: &str| {
        let mut args = SMOKE.to_vec();
        args.extend(["--out", out, "--dry-run"]);
        ok(&args, d)
    };
    let said = dry("a");
    assert!(
        said.contains("2 run(s): 2 done, 0 begun, 0 to start; 0 file(s) to make")
            && said.contains("done         runs/graph-world-128-k10-s15-symmetric-seed0-64-16-16/mp-vin-r2-cpu-e2-s0"),
        "{said}"
    );
    let said = dry("fresh");
    assert!(
        said.contains("to make      data/graph-world-128-k10-s15-symmetric-seed0-64-16-16.npz")
            && said.contains(
                "to start     runs/graph-world-128-k10-s15-symmetric-seed0-64-16-16/vin-cpu-e2-s0"
            )
            && said.contains("2 run(s): 0 done, 0 begun, 2 to start; 1 file(s) to make"),
        "{said}"
    );
    assert!(!d.join("fresh").exists());

    // Both runs killed during their second epoch (their 10th file replacement) ...
    let mut args = SMOKE.to_vec();
    args.extend(["--out", "b"]);
    let killed = e2plan_with_env(&args, d, &[("E2PLAN_REPRO_ABORT_AT_RENAME", "10")]);
    assert!(!killed.status.success());
    let err = String::from_utf8_lossy(&killed.stderr);
    assert!(
        err.contains("2 run(s) failed") && err.contains("run the same command again"),
        "{err}"
    );
    assert!(String::from_utf8_lossy(&killed.stdout).contains("FAILED"));
    let said = dry("b");
    assert!(
        said.contains(
            "epoch 1/2    runs/graph-world-128-k10-s15-symmetric-seed0-64-16-16/mp-vin-r2-cpu-e2-s0"
        ) && said.contains("2 run(s): 0 done, 2 begun, 0 to start"),
        "{said}"
    );
    // ... resume from their first epoch to the numbers of the uninterrupted runs.
    let resumed = repro("b", d);
    assert!(resumed.contains("2 of 2 cells scored"), "{resumed}");
    assert_eq!(figures(&d.join("b")), rows);
    let run_b =
        d.join("b/runs/graph-world-128-k10-s15-symmetric-seed0-64-16-16/mp-vin-r2-cpu-e2-s0");
    let provenance: serde_json::Value =
        serde_json::from_str(&read(&run_b.join("repro.json"))).unwrap();
    assert_eq!(provenance["attempts"][1]["from_epoch"], 1);

    // A run directory with other settings is refused, not reused.
    let config = run.join("config.json");
    let changed = read(&config).replace("\"epochs\": 2", "\"epochs\": 3");
    std::fs::write(&config, changed).unwrap();
    let mut args = SMOKE.to_vec();
    args.extend(["--out", "a"]);
    fails(
        &args,
        d,
        &["mp-vin-r2-cpu-e2-s0", "`epochs` in config.json differs"],
    );

    // --report-only writes the table from what is there and trains nothing; --summary
    // replaces the README's table between its markers and nothing else.
    std::fs::write(
        d.join("README.md"),
        "# x\n\n<!-- e2plan repro summary: begin -->\nold\n<!-- e2plan repro summary: end -->\n\ntail\n",
    )
    .unwrap();
    let report_only = |extra: &[&str]| {
        let mut args = vec![
            "repro",
            "table1-graph128",
            "--budget",
            "smoke",
            "--out",
            "b",
            "--report-only",
        ];
        args.extend(extra);
        ok(&args, d)
    };
    let report = report_only(&["--markdown", "docs/results.md", "--summary", "README.md"]);
    let readme = read(&d.join("README.md"));
    assert!(
        readme.starts_with("# x\n\n<!-- e2plan repro summary: begin -->\n| method | Graph World 128 | paper |")
            && readme.contains("| MP-VIN R² | ")
            && readme.contains("70.24 ± 2.69")
            && readme.contains("`e2plan repro table1-graph128 --budget smoke --out b --report-only --markdown docs/results.md --summary README.md`")
            && readme.ends_with("<!-- e2plan repro summary: end -->\n\ntail\n")
            && !readme.contains("old"),
        "{readme}"
    );
    assert!(
        report.contains("2 of 2 cells scored") && !report.contains("started"),
        "{report}"
    );
    let docs = read(&d.join("docs/results.md"));
    assert!(
        docs.contains("](../b/pictures/table1-graph128-smoke-graph-world-128-curves.png)"),
        "{docs}"
    );

    // Runs not finished (their metrics there, their test.json not yet): the table links no
    // picture of them, and the old picture is removed.
    let mut summaries = 0;
    for run in walk(&d.join("b/runs")) {
        if run.file_name().is_some_and(|n| n == "test.json") {
            std::fs::remove_file(run).unwrap();
            summaries += 1;
        }
    }
    assert_eq!(summaries, 2);
    let report = report_only(&[]);
    assert!(report.contains("0 of 2 cells scored"), "{report}");
    let md = read(&d.join("b/results.md"));
    assert!(!md.contains("curves.png"), "{md}");
    assert!(
        !d.join("b/pictures/table1-graph128-smoke-graph-world-128-curves.png")
            .exists()
    );
}

#[test]
fn experiments_that_cannot_work_are_refused_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    fails(
        &["repro", "table9"],
        d,
        &["table9", "expected a built-in experiment", "table1-grid15"],
    );
    fails(
        &["repro", "table1-graph128", "--jobs", "0"],
        d,
        &["--jobs", "expected at least 1"],
    );
    std::fs::write(
        d.join("mine.toml"),
        "name = \"mine\"\ntitle = \"x\"\nsection = \"y\"\ncolour = 3\n",
    )
    .unwrap();
    fails(
        &["repro", "mine.toml"],
        d,
        &["mine.toml", "unknown field `colour`"],
    );
    fails(
        &["repro", "missing.toml"],
        d,
        &["missing.toml", "cannot read it"],
    );
    std::fs::write(d.join("notes.md"), "no markers here\n").unwrap();
    fails(
        &[
            "repro",
            "table1-graph128",
            "--budget",
            "smoke",
            "--report-only",
            "--summary",
            "notes.md",
        ],
        d,
        &["notes.md", "expected the lines", "found neither"],
    );
    assert_eq!(
        std::fs::read_to_string(d.join("notes.md")).unwrap(),
        "no markers here\n"
    );
    fails(
        &["repro", "table1-graph128", "--methods", "VIN,MP-VIN R3"],
        d,
        &[
            "--methods",
            "expected names of the experiments' methods",
            "`MP-VIN R3`",
        ],
    );
    // --methods keeps only the methods named, in the plan and in the table.
    ok(
        &[
            "repro",
            "table1-graph128",
            "--budget",
            "smoke",
            "--methods",
            "MP-VIN R²",
            "--out",
            "only",
            "--report-only",
        ],
        d,
    );
    let table = std::fs::read_to_string(d.join("only/results.md")).unwrap();
    assert!(table.contains("| MP-VIN R² |"), "{table}");
    assert!(!table.contains("| VIN |"), "{table}");
    assert!(table.contains("--methods \"MP-VIN R²\""), "{table}");
    // A name may hold ", ": the names are split only at a comma without a space after it.
    ok(
        &[
            "repro",
            "table1-miniworld-grid15",
            "--budget",
            "cpu",
            "--methods",
            "VIN,MP-VIN R²⋊D8, plain mapper",
            "--methods",
            "SymVIN D4, known map",
            "--out",
            "comma",
            "--report-only",
        ],
        d,
    );
    let table = std::fs::read_to_string(d.join("comma/results.md")).unwrap();
    for kept in [
        "| VIN |",
        "| MP-VIN R²⋊D8, plain mapper |",
        "| SymVIN D4, known map |",
    ] {
        assert!(table.contains(kept), "{kept} in {table}");
    }
    assert!(!table.contains("| MP-VIN R²⋊D8 |"), "{table}");
    let listed = ok(&["repro", "--list"], d);
    for name in [
        "table1-grid15",
        "table1-grid27",
        "table1-graph128",
        "table1-graph128-paper-rule",
        "table1-graph256",
        "ablation-group",
        "data-efficiency",
        "size-generalisation",
    ] {
        assert!(listed.contains(name), "{name} missing from:\n{listed}");
    }
    assert!(!e2plan(&["repro"], d).status.success());
}

/// `recompute_edges = true` in an experiment file trains its runs with `--recompute-edges`:
/// the run's `config.json` says so, and the run directory's name is the method's usual one.
#[test]
fn an_experiment_can_train_with_recomputed_edges() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let experiment = one_method_experiment(
        "recompute",
        "MP-VIN R²",
        "model = \"mp-vin\"\nvariant = \"r2\"\nrecompute_edges = true",
    );
    std::fs::write(d.join("recompute.toml"), experiment).unwrap();
    ok(
        &[
            "repro",
            "recompute.toml",
            "--budget",
            "smoke",
            "--out",
            "out",
        ],
        d,
    );
    let runs: Vec<_> = walk(&d.join("out/runs"))
        .into_iter()
        .filter(|p| p.ends_with("config.json"))
        .collect();
    assert_eq!(runs.len(), 1, "{runs:?}");
    let run = runs[0].parent().unwrap();
    assert!(
        run.file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with("mp-vin-r2-"),
        "{}",
        run.display()
    );
    let config: serde_json::Value = serde_json::from_str(&read(&runs[0])).unwrap();
    assert_eq!(config["planner"]["recompute_edges"], true, "{config}");
    assert!(run.join("test.json").exists());
}

/// A finished Sym-MP-VIN run written before `fold_messages` existed (its `config.json`
/// without the field) is still the experiment's run: `repro` neither refuses nor redoes it.
#[test]
fn a_run_from_before_the_fold_is_still_the_experiments_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let experiment = one_method_experiment(
        "fold",
        "MP-VIN R²⋊C4",
        "model = \"sym-mp-vin\"\nvariant = \"r2\"\ngroup = \"c4\"",
    );
    std::fs::write(d.join("fold.toml"), experiment).unwrap();
    let repro = ["repro", "fold.toml", "--budget", "smoke", "--out", "out"];
    ok(&repro, d);
    let configs: Vec<_> = walk(&d.join("out/runs"))
        .into_iter()
        .filter(|p| p.ends_with("config.json"))
        .collect();
    assert_eq!(configs.len(), 1, "{configs:?}");
    let mut config: serde_json::Value = serde_json::from_str(&read(&configs[0])).unwrap();
    assert_eq!(config["planner"]["fold_messages"], true, "{config}");
    config["planner"]
        .as_object_mut()
        .unwrap()
        .remove("fold_messages");
    std::fs::write(&configs[0], config.to_string()).unwrap();
    let test = configs[0].with_file_name("test.json");
    let written = |p: &Path| std::fs::metadata(p).unwrap().modified().unwrap();
    let before = (read(&test), written(&test));
    ok(&repro, d);
    assert_eq!(
        (read(&test), written(&test)),
        before,
        "the finished run is not redone"
    );
}

/// A run whose summary is here without its checkpoints (results commit only summaries),
/// asked for a scoring it does not have, is refused in one line that says how to redo it.
#[test]
fn a_summary_without_checkpoints_is_refused_with_the_way_out() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let experiment = one_method_experiment("bare", "GCN-VIN", "model = \"gcn-vin\"");
    std::fs::write(d.join("bare.toml"), experiment).unwrap();
    let repro = ["repro", "bare.toml", "--budget", "smoke", "--out", "out"];
    ok(&repro, d);
    let files = walk(&d.join("out/runs"));
    let eval = files
        .iter()
        .find(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("eval-")
        })
        .expect("a scoring");
    let run = eval.parent().unwrap();
    std::fs::remove_dir_all(run.join("epochs")).unwrap();
    std::fs::remove_file(eval).unwrap();
    let out = e2plan(&repro, d);
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!out.status.success(), "{text}");
    assert!(!text.contains("panicked"), "{text}");
    assert!(
        text.contains("only its summary is here, not its checkpoints: move it away"),
        "{text}"
    );
    assert!(run.join("test.json").exists(), "nothing is deleted");
}

/// An experiment file named `name` with one method (`settings`: its lines after the name) on
/// one column of 16-node graphs, and every budget a one-seed, one-epoch run of 8 graphs (every
/// budget must be there; the tests run the smoke one).
fn one_method_experiment(name: &str, method: &str, settings: &str) -> String {
    let budgets: String = ["smoke", "cpu", "paper"]
        .map(|b| {
            format!("[budgets.{b}]\nseeds = 1\npreset = \"cpu\"\nepochs = 1\ntrain = 8\nval = 4\ntest = 4\n")
        })
        .concat();
    format!(
        r#"
name = "{name}"
title = "{name}"
section = "§V-B"

[datasets.g]
world = "graph-world"
nodes = 16
k = 4
extent = 4.0

{budgets}
[[methods]]
name = "{method}"
{settings}

[[columns]]
name = "Graph World 16"
train = "g"
"#
    )
}

/// Every file under `dir`.
fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            files.extend(walk(&path));
        } else {
            files.push(path);
        }
    }
    files
}
