//! Where a run's numbers came from: the commit of the e2plan that trained it and the machine
//! it ran on, one entry per attempt (a resumed run has several), in the run's `repro.json`.

use std::path::Path;
use std::time::SystemTime;

use e2plan_worlds::atomic::write_atomically;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The commit this program was built from (`git describe --always --dirty`; `unknown`
/// outside a git checkout).
pub const COMMIT: &str = env!("E2PLAN_COMMIT");

/// The file in each run directory.
pub const FILE: &str = "repro.json";

/// One attempt at a run: who started it, where and when, and when it finished.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Attempt {
    /// [`COMMIT`] of the program.
    pub commit: String,
    /// [`machine`] it ran on.
    pub machine: String,
    /// Epochs already done when it started.
    pub from_epoch: usize,
    /// When it started (UTC, RFC 3339).
    pub started: String,
    /// When training and evaluation finished; absent if it was interrupted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub finished: Option<String>,
}

/// Every attempt at a run, oldest first.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The attempts.
    pub attempts: Vec<Attempt>,
}

impl Provenance {
    /// The run's record (empty for a run the harness did not train).
    ///
    /// # Errors
    /// [`Error::File`] for a `repro.json` that exists but does not parse.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(FILE);
        match std::fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text)
                .map_err(|e| Error::file(&path, format!("expected the run's provenance: {e}"))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Self::default()),
            Err(e) => Err(Error::file(&path, e.to_string())),
        }
    }

    /// Appends an attempt by this program on this machine, starting now, and writes the file.
    ///
    /// # Errors
    /// [`Error::File`] when the file cannot be read or written.
    pub fn start(dir: &Path, from_epoch: usize) -> Result<Self> {
        let mut p = Self::read(dir)?;
        p.attempts.push(Attempt {
            commit: COMMIT.to_owned(),
            machine: machine(),
            from_epoch,
            started: now(),
            finished: None,
        });
        p.write(dir)?;
        Ok(p)
    }

    /// Marks the last attempt finished now, and writes the file.
    ///
    /// # Errors
    /// [`Error::File`] when the file cannot be written.
    pub fn finish(mut self, dir: &Path) -> Result<()> {
        if let Some(a) = self.attempts.last_mut() {
            a.finished = Some(now());
        }
        self.write(dir)
    }

    fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(FILE);
        let text = serde_json::to_string_pretty(self).expect("provenance serialises");
        write_atomically(&path, |w| std::io::Write::write_all(w, text.as_bytes()))
            .map_err(|e| Error::file(&path, e.to_string()))
    }

    /// The distinct commits, in order, joined by ` + ` (`unrecorded` without attempts).
    pub fn commits(&self) -> String {
        self.distinct(|a| &a.commit)
    }

    /// The distinct machines, in order, joined by ` + `.
    pub fn machines(&self) -> String {
        self.distinct(|a| &a.machine)
    }

    /// When the last attempt finished.
    pub fn finished(&self) -> Option<String> {
        self.attempts.last()?.finished.clone()
    }

    fn distinct(&self, f: fn(&Attempt) -> &String) -> String {
        let mut seen: Vec<&str> = Vec::new();
        for a in &self.attempts {
            if !seen.contains(&f(a).as_str()) {
                seen.push(f(a));
            }
        }
        if seen.is_empty() {
            "unrecorded".into()
        } else {
            seen.join(" + ")
        }
    }
}

/// The time now, UTC, to the second.
pub fn now() -> String {
    humantime::format_rfc3339_seconds(SystemTime::now()).to_string()
}

/// This machine, as the tables name it: CPU model, CPUs this process may use, memory
/// (`AMD EPYC, 2 CPUs, 23.5 GiB`).
pub fn machine() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, m)| m.trim().to_owned())
        .unwrap_or_else(|| std::env::consts::ARCH.to_owned());
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
    let memory = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))
        .and_then(|l| l.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map(|kib| format!(", {:.1} GiB", kib / (1024.0 * 1024.0)))
        .unwrap_or_default();
    format!("{model}, {cpus} CPUs{memory}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attempts_are_appended_and_the_last_is_finished() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(
            Provenance::read(dir.path()).unwrap().commits(),
            "unrecorded"
        );
        Provenance::start(dir.path(), 0).unwrap();
        Provenance::start(dir.path(), 3)
            .unwrap()
            .finish(dir.path())
            .unwrap();
        let p = Provenance::read(dir.path()).unwrap();
        assert_eq!(p.attempts.len(), 2);
        assert!(p.attempts[0].finished.is_none());
        assert_eq!(p.attempts[1].from_epoch, 3);
        assert_eq!(p.commits(), COMMIT);
        assert!(p.finished().unwrap().ends_with('Z'));
    }
}
