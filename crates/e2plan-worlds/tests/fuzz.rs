//! Every reader of the worlds crate on thousands of damaged inputs: an error or a valid
//! result, never a panic or an abort, within a fixed memory cap (the process's address space
//! is limited, so an allocation sized by a damaged header would abort the test).
//!
//! The inputs are valid files mutated in three ways, all from a fixed seed: the file's bytes
//! (flips, overwrites, truncations, repeats), the `.npy` headers of an uncompressed copy (so
//! that the header parsing is reached past the zip's checksums), and the arrays themselves,
//! rewritten with extreme values (indices out of range, offsets out of order, NaN, ±∞) so that
//! the dataset's own checks are reached.

use std::io::Write;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use e2plan_worlds::atomic::write_atomically;
use e2plan_worlds::gppn::{GppnActionOrder, import_gppn};
use e2plan_worlds::npz::{NpzReader, NpzWriter};
use e2plan_worlds::{Dataset, GraphJson, GraphWorldConfig, GridWorldConfig, SplitSizes, generate};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// The address-space cap of this test process.
const MEMORY_CAP: u64 = 4 << 30;

fn cap_memory() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let limit = libc::rlimit {
            rlim_cur: MEMORY_CAP,
            rlim_max: MEMORY_CAP,
        };
        // SAFETY: setrlimit reads the struct; lowering our own limit is always allowed.
        let status = unsafe { libc::setrlimit(libc::RLIMIT_AS, &limit) };
        assert_eq!(status, 0, "the memory cap is set");
    });
}

/// Runs `read` and fails the test if it panics (an error or a value are both fine).
fn survives(what: &str, read: impl FnOnce()) {
    if catch_unwind(AssertUnwindSafe(read)).is_err() {
        panic!("{what}: the reader panicked");
    }
}

/// `bytes` damaged once: a flipped bit, an overwritten byte run, a truncation, a repeated
/// chunk, or an inserted run of a random byte.
fn mutate(bytes: &[u8], rng: &mut StdRng) -> Vec<u8> {
    let mut b = bytes.to_vec();
    if b.is_empty() {
        return b;
    }
    let at = rng.random_range(0..b.len());
    match rng.random_range(0..5) {
        0 => b[at] ^= 1 << rng.random_range(0..8),
        1 => {
            let end = (at + rng.random_range(1..16)).min(b.len());
            let v = [0u8, 0xff, 0x7f, 0x80][rng.random_range(0..4)];
            b[at..end].fill(v);
        }
        2 => b.truncate(at),
        3 => {
            let end = (at + rng.random_range(1..64)).min(b.len());
            let chunk = b[at..end].to_vec();
            b.splice(at..at, chunk);
        }
        _ => {
            let v: u8 = rng.random();
            b.splice(at..at, std::iter::repeat_n(v, rng.random_range(1..8)));
        }
    }
    b
}

/// One array of a file: its name, shape and values, in its own dtype.
#[derive(Clone)]
enum Values {
    U8(Vec<u8>),
    I8(Vec<i8>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    U32(Vec<u32>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

#[derive(Clone)]
struct Array {
    name: String,
    shape: Vec<usize>,
    values: Values,
}

fn read_arrays(path: &Path) -> Vec<Array> {
    let mut r = NpzReader::open(path).unwrap();
    r.infos()
        .unwrap()
        .into_iter()
        .map(|info| {
            let any = vec![None; info.shape.len()];
            let values = match info.dtype.as_str() {
                "|u1" => Values::U8(r.read(&info.name, &any).unwrap().0),
                "|i1" => Values::I8(r.read(&info.name, &any).unwrap().0),
                "<i4" => Values::I32(r.read(&info.name, &any).unwrap().0),
                "<i8" => Values::I64(r.read(&info.name, &any).unwrap().0),
                "<u4" => Values::U32(r.read(&info.name, &any).unwrap().0),
                "<f4" => Values::F32(r.read(&info.name, &any).unwrap().0),
                "<f8" => Values::F64(r.read(&info.name, &any).unwrap().0),
                other => panic!("{}: dtype {other}", info.name),
            };
            Array {
                shape: info.shape.iter().map(|&s| s as usize).collect(),
                name: info.name,
                values,
            }
        })
        .collect()
}

fn write_arrays(path: &Path, arrays: &[Array]) {
    write_atomically(path, |w| {
        let mut npz = NpzWriter::new(w);
        for a in arrays {
            match &a.values {
                Values::U8(v) => npz.add(&a.name, &a.shape, v)?,
                Values::I8(v) => npz.add(&a.name, &a.shape, v)?,
                Values::I32(v) => npz.add(&a.name, &a.shape, v)?,
                Values::I64(v) => npz.add(&a.name, &a.shape, v)?,
                Values::U32(v) => npz.add(&a.name, &a.shape, v)?,
                Values::F32(v) => npz.add(&a.name, &a.shape, v)?,
                Values::F64(v) => npz.add(&a.name, &a.shape, v)?,
            }
        }
        npz.finish().map(|_| ())
    })
    .unwrap();
}

/// One element of one array (the metadata excepted) set to an extreme value of its dtype.
fn mutate_array(arrays: &[Array], rng: &mut StdRng) -> Vec<Array> {
    let mut out = arrays.to_vec();
    let candidates: Vec<usize> = (0..out.len())
        .filter(|&i| out[i].name != "metadata" && out[i].shape.iter().product::<usize>() > 0)
        .collect();
    let a = &mut out[candidates[rng.random_range(0..candidates.len())]];
    let n = a.shape.iter().product::<usize>();
    let i = rng.random_range(0..n);
    let pick = rng.random_range(0..4);
    match &mut a.values {
        Values::U8(v) => v[i] = [0, 1, 2, u8::MAX][pick],
        Values::I8(v) => v[i] = [-1, 4, i8::MIN, i8::MAX][pick],
        Values::I32(v) => v[i] = [-1, -2, i32::MAX, 1 << 20][pick],
        Values::I64(v) => v[i] = [-1, i64::MAX, i64::MIN, 1 << 40][pick],
        Values::U32(v) => v[i] = [u32::MAX, 1 << 20, 0, 7][pick],
        Values::F32(v) => v[i] = [f32::NAN, f32::INFINITY, -3e38, 0.0][pick],
        Values::F64(v) => v[i] = [f64::NAN, 2.0, -1.0, 1e300][pick],
    }
    out
}

/// An uncompressed copy of an `.npz` file (the same members, stored), so that mutations of
/// its bytes reach the `.npy` headers instead of the deflate stream.
fn stored_copy(path: &Path, out: &Path) {
    let mut src = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
    let mut dst = zip::ZipWriter::new(std::fs::File::create(out).unwrap());
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for i in 0..src.len() {
        let mut f = src.by_index(i).unwrap();
        let name = f.name().to_owned();
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut f, &mut bytes).unwrap();
        dst.start_file(name, stored).unwrap();
        dst.write_all(&bytes).unwrap();
    }
    dst.finish().unwrap();
}

struct Inputs {
    dir: tempfile::TempDir,
    graph: PathBuf,
    grid: PathBuf,
    gppn: PathBuf,
    json: String,
}

fn inputs() -> Inputs {
    let dir = tempfile::tempdir().unwrap();
    let sizes = SplitSizes {
        train: 3,
        val: 1,
        test: 2,
    };
    let graph_world = GraphWorldConfig {
        nodes: 12,
        k: 4,
        extent: 4.0,
        ..Default::default()
    };
    let graphs = generate::graph_world(&graph_world, sizes, 1, &|_| {}).unwrap();
    let graph = dir.path().join("graph.npz");
    graphs.write(&graph).unwrap();
    let mazes = generate::grid_world(&GridWorldConfig { size: 9 }, sizes, 2, &|_| {}).unwrap();
    let grid = dir.path().join("grid.npz");
    mazes.write(&grid).unwrap();
    // A GPPN 9-array file of the mazes: 1 = free, goal map, one-hot policy (4abs-cc), f64.
    let gppn = dir.path().join("gppn.npz");
    let m = 9;
    let mut arrays = Vec::new();
    for (k, split) in [&mazes.train, &mazes.val, &mazes.test]
        .into_iter()
        .enumerate()
    {
        let n = split.len();
        let mut maze = Vec::new();
        let mut goal = vec![0f64; n * m * m];
        let mut policy = vec![0f64; n * 4 * m * m];
        for (s, sample) in split.iter().enumerate() {
            let g = sample.graph();
            maze.extend(g.obstacles().iter().map(|&o| if o { 0.0 } else { 1.0 }));
            goal[s * m * m + g.goal()] = 1.0;
            for c in 0..m * m {
                if let Some(a) = sample.grid_action(c) {
                    policy[(s * 4 + a as usize) * m * m + c] = 1.0;
                }
            }
        }
        for (j, (shape, values)) in [
            (vec![n, m, m], maze),
            (vec![n, 1, m, m], goal),
            (vec![n, 4, 1, m, m], policy),
        ]
        .into_iter()
        .enumerate()
        {
            arrays.push(Array {
                name: format!("arr_{}", 3 * k + j),
                shape,
                values: Values::F64(values),
            });
        }
    }
    write_arrays(&gppn, &arrays);
    let json = serde_json::to_string(&GraphJson::from_sample(&graphs.test[0])).unwrap();
    Inputs {
        dir,
        graph,
        grid,
        gppn,
        json,
    }
}

#[test]
fn dataset_and_gppn_readers_survive_damaged_files() {
    cap_memory();
    let inputs = inputs();
    let mut rng = StdRng::seed_from_u64(17);
    let damaged = inputs.dir.path().join("damaged.npz");
    for (name, path) in [
        ("graph dataset", &inputs.graph),
        ("grid dataset", &inputs.grid),
        ("gppn file", &inputs.gppn),
    ] {
        let read = |p: &Path| {
            if name == "gppn file" {
                let _ = import_gppn(p, GppnActionOrder::Auto);
            } else {
                let _ = Dataset::read(p);
            }
        };
        let bytes = std::fs::read(path).unwrap();
        let stored = inputs.dir.path().join("stored.npz");
        stored_copy(path, &stored);
        let stored_bytes = std::fs::read(&stored).unwrap();
        for round in 0..600 {
            let source = if round % 2 == 0 {
                &bytes
            } else {
                &stored_bytes
            };
            std::fs::write(&damaged, mutate(source, &mut rng)).unwrap();
            survives(&format!("{name}, byte round {round}"), || read(&damaged));
        }
        let arrays = read_arrays(path);
        for round in 0..300 {
            write_arrays(&damaged, &mutate_array(&arrays, &mut rng));
            survives(&format!("{name}, array round {round}"), || read(&damaged));
        }
    }
}

#[test]
fn json_graph_reader_survives_damaged_text() {
    cap_memory();
    let inputs = inputs();
    let mut rng = StdRng::seed_from_u64(18);
    let path = inputs.dir.path().join("damaged.json");
    let mut parsed = 0;
    for round in 0..3000 {
        let text = mutate(inputs.json.as_bytes(), &mut rng);
        std::fs::write(&path, &text).unwrap();
        survives(&format!("json round {round}"), || {
            if let Ok((json, _)) = GraphJson::read(&path) {
                parsed += 1;
                let _ = json.to_sample();
            }
        });
    }
    assert!(parsed > 0, "some mutations stay valid JSON graphs");
}
