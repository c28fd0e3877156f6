//! Atomic file writes: every file e2plan writes is written to a temporary file beside it,
//! flushed, synced and renamed over its destination, so a failed or killed writer leaves the
//! destination as it was (or absent), never half-written.
//!
//! Temporary files are named `.e2plan-<pid>-<n>.tmp<.ext>` in the destination's directory: short
//! (a legal long destination name stays legal), with the destination's extension kept for the
//! tools that choose a format by it. One left behind by a killed process is removed by the
//! next write into that directory ([`remove_stale_temporaries`]).
//!
//! **A test hook.** With the environment variable `E2PLAN_ABORT_AT_RENAME=N` the process
//! aborts (as a kill would stop it) just before its `N`-th rename of a temporary file over its
//! destination, 1-based; the tests use it to stop a training run at every point where a file
//! changes and check that the run resumes as if nothing had happened.

use std::fs::{self, File};
use std::io::{self, BufWriter};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::error::{Error, Result};

/// Writes `path` atomically: the content goes to a temporary file beside it, which is
/// flushed, synced and renamed over `path` only when `write` succeeds. On failure the
/// temporary file is removed and an existing `path` is untouched.
///
/// # Errors
/// [`Error::File`] naming `path` when creating, writing or renaming fails.
pub fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> io::Result<()>,
) -> Result<()> {
    if let Some(dir) = parent(path) {
        remove_stale_temporaries(dir);
    }
    let tmp = temporary_path(path);
    let result = (|| {
        let mut w = BufWriter::new(File::create(&tmp)?);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        replace(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = fs::remove_file(&tmp);
        Error::file(path, format!("could not write the file: {e}"))
    })
}

/// `dir/.e2plan-<pid>-<n>.tmp<.ext>` beside `path`, unique within this process.
pub fn temporary_path(path: &Path) -> PathBuf {
    static NEXT: AtomicUsize = AtomicUsize::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    let ext = path
        .extension()
        .map(|e| format!(".{}", e.to_string_lossy()))
        .unwrap_or_default();
    path.with_file_name(format!("{PREFIX}{}-{n}{TAG}{ext}", std::process::id()))
}

/// Renames the finished temporary file `tmp` over `path` (the commit of an atomic write).
///
/// # Errors
/// The rename's I/O error.
pub fn replace(tmp: &Path, path: &Path) -> io::Result<()> {
    abort_if_asked();
    fs::rename(tmp, path)
}

/// Removes the temporary files in `dir` whose writing process is no longer running (a kill
/// leaves them behind). Files of running processes, and anything not named as an e2plan
/// temporary, are left alone; errors are ignored (the next write tries again).
pub fn remove_stale_temporaries(dir: &Path) {
    let Ok(entries) = fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(pid) = name.to_str().and_then(temporary_pid) else {
            continue;
        };
        if pid != std::process::id() && !process_alive(pid) {
            let _ = fs::remove_file(entry.path());
        }
    }
}

const PREFIX: &str = ".e2plan-";
const TAG: &str = ".tmp";

/// The writer's pid of an e2plan temporary file name, `None` for any other name.
fn temporary_pid(name: &str) -> Option<u32> {
    let rest = name.strip_prefix(PREFIX)?;
    let (pid, rest) = rest.split_once('-')?;
    let (n, _) = rest.split_once(TAG)?;
    n.parse::<usize>().ok()?;
    pid.parse().ok()
}

fn process_alive(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        true // without /proc, never remove another process's file
    }
}

fn parent(path: &Path) -> Option<&Path> {
    match path.parent() {
        Some(p) if p.as_os_str().is_empty() => Some(Path::new(".")),
        other => other,
    }
}

/// The test hook of the module docs.
fn abort_if_asked() {
    static RENAMES: AtomicUsize = AtomicUsize::new(0);
    let Some(at) = std::env::var("E2PLAN_ABORT_AT_RENAME")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
    else {
        return;
    };
    if RENAMES.fetch_add(1, Ordering::SeqCst) + 1 == at {
        std::process::abort();
    }
}

#[cfg(test)]
mod tests {
    use std::io::Write;

    use super::*;

    #[test]
    fn failed_writes_keep_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keep.txt");
        fs::write(&path, b"old").unwrap();
        let err = write_atomically(&path, |w| {
            w.write_all(b"partial")?;
            Err(io::Error::other("boom"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("keep.txt"));
        assert_eq!(fs::read(&path).unwrap(), b"old");
        assert_eq!(
            fs::read_dir(dir.path()).unwrap().count(),
            1,
            "no temporary left behind"
        );
    }

    /// The temporary name is short and keeps the extension; a destination name of the
    /// file system's maximum length (255 bytes) can still be written.
    #[test]
    fn temporaries_are_short_and_long_names_can_be_written() {
        let dir = tempfile::tempdir().unwrap();
        let name = format!("{}.png", "a".repeat(251));
        let path = dir.path().join(&name);
        let tmp = temporary_path(&path);
        let tmp_name = tmp.file_name().unwrap().to_str().unwrap();
        assert!(
            tmp_name.len() < 40 && tmp_name.ends_with(".tmp.png"),
            "{tmp_name}"
        );
        write_atomically(&path, |w| w.write_all(b"x")).unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"x");
    }

    /// A temporary of a dead process is removed by the next write into its directory; one of
    /// a live process, and other files, are not.
    #[test]
    fn stale_temporaries_of_dead_processes_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        // pid 0 is never a user process, so /proc/0 does not exist.
        let stale = dir.path().join(".e2plan-0-3.tmp.npz");
        let live = dir
            .path()
            .join(format!(".e2plan-{}-999.tmp", std::process::id()));
        let other = dir.path().join(".e2plan-notes.txt");
        for p in [&stale, &live, &other] {
            fs::write(p, b"x").unwrap();
        }
        write_atomically(&dir.path().join("out.txt"), |w| w.write_all(b"y")).unwrap();
        if cfg!(target_os = "linux") {
            assert!(!stale.exists(), "a dead process's temporary is removed");
        }
        assert!(live.exists() && other.exists());
        assert_eq!(temporary_pid(".e2plan-12-0.tmp.png"), Some(12));
        assert_eq!(temporary_pid(".e2plan-12-x.tmp"), None);
        assert_eq!(temporary_pid("e2plan-12-0.tmp"), None);
    }
}
