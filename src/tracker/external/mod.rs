//! Closed-source (black-box) trackers behind a process protocol (Section 2: only the outputs of
//! such a tracker can be observed; derivatives are estimated by Broyden updates,
//! [`crate::implicit::broyden`]).
//!
//! The full protocol is specified in `docs/external-tracker.md`; in short:
//!
//! - **JSON lines** ([`Mode::JsonLines`], spec `external:CMD`): facecal starts `CMD` once
//!   (split like a shell would, see [`split_command`]) and keeps it alive. Every request is one
//!   JSON object on one line of the tracker's stdin, every answer one JSON object on one line
//!   of its stdout: `{"ok":true}` or `{"ok":false,"error":"…"}`. Requests:
//!   `{"op":"hello","version":1}` once after start;
//!   `{"op":"rig","path":"…/rig-….rig"}` whenever θ_T changes (a [`RigFile`](crate::io::RigFile) whose rig
//!   parameters *are* the current θ_T); `{"op":"track","frames":"….npy","out":"….npy",
//!   "warm":null|"….npy","free":null|"….npy"}` per batch. `frames` is an (F, M) float64 array of
//!   target geometries, `out` must receive the (F, n) float64 controls, `warm` (F, n) holds warm
//!   starts (rows of NaN: no warm start for that frame) and `free` (F, n) the decimation mask of
//!   [`TrackRequest::free`] (1 = may be nonzero). Closing stdin asks the tracker to exit.
//! - **One shot** ([`Mode::OneShot`], spec `external-oneshot:CMD`): per batch facecal runs
//!   `CMD --rig RIG --frames FRAMES.npy --out CONTROLS.npy [--warm WARM.npy] [--free FREE.npy]`
//!   and expects exit status 0.
//!
//! Every request has a timeout ([`ExternalOptions::timeout`], default 60 s) after which the
//! process is killed. Crashes, broken pipes, timeouts, malformed answers, wrong output shapes
//! and non-finite controls are [`Error::External`] errors that quote the tail of the process's
//! stderr; after a failure the next request starts a fresh process (and re-sends the rig).
//!
//! Preparing is cheap: rig files are written once per distinct (rig, θ) (keyed by a hash, a few
//! kept on disk), and the `rig` request is only sent when the loaded θ differs from the one of
//! the prepared tracker being used — so the Broyden loop's alternation of θ and θ + s·d costs
//! one rig file write per new θ and one `rig` request per switch.
//!
//! Files: this one holds the tracker and its rig-file cache; `protocol.rs` what is said (the
//! messages, arguments and arrays, and their checks); `process.rs` how (spawning, pipes,
//! bounded answer lines, stderr, timeouts).

mod process;
mod protocol;

pub use process::split_command;
pub use protocol::{
    check_controls, export_rig, parse_answer, Mode, MAX_LINE_BYTES, PROTOCOL_VERSION,
};

use super::Tracker;
use super::{residual, Differentiability, PreparedTracker, TrackRequest, TrackResult};
use crate::error::{Error, Result};
use crate::io::npy::{read_array, write_npy_f64};
use crate::rig::{Rig, RigExt};
use process::{Process, TempDir, WAIT};
use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Duration;

/// Default per-request timeout.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(60);
/// Options of [`ExternalTracker`].
#[derive(Clone, Debug)]
pub struct ExternalOptions {
    /// Protocol mode (default JSON lines).
    pub mode: Mode,
    /// Per-request timeout (default [`DEFAULT_TIMEOUT`]); the process is killed when exceeded.
    pub timeout: Duration,
    /// How many rig files (distinct θ) are kept on disk (default 8, at least 1).
    pub rig_cache: usize,
}

impl Default for ExternalOptions {
    fn default() -> Self {
        ExternalOptions {
            mode: Mode::JsonLines,
            timeout: DEFAULT_TIMEOUT,
            rig_cache: 8,
        }
    }
}

struct State {
    process: Option<Process>,
    /// Key of the rig the running process has loaded.
    loaded: Option<u64>,
    /// Rig files on disk, least recently used first.
    rigs: Vec<(u64, PathBuf)>,
    /// Timeouts in a row (reset by an answered `track`).
    timeouts: usize,
    /// Set after [`MAX_TIMEOUTS`] timeouts in a row: every later request fails at once with it.
    gave_up: Option<String>,
}

/// Timeouts in a row after which the tracker is given up: a hung tracker must cost minutes,
/// not a timeout (or two, with the retry) per frame for hours.
pub const MAX_TIMEOUTS: usize = 3;

/// A black-box tracker run as a separate process. See the module docs.
///
/// `Send + Sync`: the process sits behind a mutex, so concurrent callers are served one batch
/// at a time. Results are as deterministic as the tracker program.
pub struct ExternalTracker {
    command: String,
    argv: Vec<String>,
    opts: ExternalOptions,
    // Declared before `dir`: the process is stopped before its files are removed.
    state: Mutex<State>,
    dir: TempDir,
    files: AtomicU64,
}

impl std::fmt::Debug for ExternalTracker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ExternalTracker")
            .field("command", &self.command)
            .field("opts", &self.opts)
            .finish()
    }
}

impl ExternalTracker {
    /// A tracker running `command` (split by [`split_command`]). The process starts on first
    /// use, so a command that does not exist is reported by [`Tracker::prepare`].
    pub fn new(command: &str, opts: ExternalOptions) -> Result<Self> {
        let argv = split_command(command)?;
        if opts.timeout.is_zero() {
            return Err(Error::invalid("external tracker timeout must be positive"));
        }
        Ok(ExternalTracker {
            command: command.to_string(),
            argv,
            opts,
            state: Mutex::new(State {
                process: None,
                loaded: None,
                rigs: Vec::new(),
                timeouts: 0,
                gave_up: None,
            }),
            dir: TempDir::new()?,
            files: AtomicU64::new(0),
        })
    }

    /// The command line as given.
    pub fn command(&self) -> &str {
        &self.command
    }

    /// The options.
    pub fn options(&self) -> &ExternalOptions {
        &self.opts
    }

    fn err(&self, message: impl Into<String>) -> Error {
        Error::External {
            command: self.command.clone(),
            message: message.into(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn temp_path(&self, stem: &str, ext: &str) -> PathBuf {
        let k = self.files.fetch_add(1, Ordering::Relaxed);
        self.dir.0.join(format!("{stem}-{k}.{ext}"))
    }

    fn spawn(&self) -> Result<Process> {
        let mut p = Process::start(&self.argv).map_err(|m| self.err(m))?;
        match p.exchange(&protocol::hello(), self.opts.timeout) {
            Ok(Ok(v)) => {
                if let Some(m) = protocol::version_mismatch(&v) {
                    let _ = p.kill_with(String::new());
                    return Err(self.err(m));
                }
                Ok(p)
            }
            Ok(Err(m)) => {
                let _ = p.kill_with(String::new());
                Err(self.err(format!("refused `hello`: {m}{}", p.stderr.text(WAIT))))
            }
            Err(m) => Err(self.err(format!("{m}{}", p.stderr.text(WAIT)))),
        }
    }

    /// One request to the running process (started if needed). On a protocol failure the
    /// process is dropped, so the next request starts afresh.
    fn request(&self, st: &mut State, msg: &serde_json::Value) -> Result<serde_json::Value> {
        if st.process.is_none() {
            st.loaded = None;
            st.process = Some(self.spawn()?);
        }
        let p = st.process.as_mut().expect("process just started");
        let answer = p.exchange(msg, self.opts.timeout);
        let (timed_out, broke_ids) = (p.timed_out, p.broke_ids);
        if let (true, Err(m)) = (broke_ids, &answer) {
            // Answers that may belong to other frames: no later answer can be trusted.
            st.process = None;
            st.loaded = None;
            let m =
                format!("{m}; the tracker was given up (its answers may belong to other frames)");
            st.gave_up = Some(m.clone());
            return Err(self.err(m));
        }
        // Only an answered `track` shows the tracker works: a fresh process loads its rig
        // quickly and may hang on every frame.
        if timed_out || msg.get("op").and_then(|v| v.as_str()) == Some("track") {
            self.count_timeout(st, timed_out, answer.as_ref().err())?;
        }
        let p = st.process.as_mut().expect("process still there");
        match answer {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(m)) => {
                let op = msg.get("op").and_then(|v| v.as_str()).unwrap_or("?");
                Err(self.err(format!(
                    "answered `{op}` with an error: {m}{}",
                    p.stderr.text(Duration::ZERO)
                )))
            }
            Err(m) => {
                let tail = p.stderr.text(WAIT);
                st.process = None;
                st.loaded = None;
                Err(self.err(format!("{m}{tail}")))
            }
        }
    }

    /// Counts a timeout in a row (`timed_out`), or resets the count; after [`MAX_TIMEOUTS`]
    /// the tracker is given up and the error says so.
    fn count_timeout(&self, st: &mut State, timed_out: bool, why: Option<&String>) -> Result<()> {
        if !timed_out {
            st.timeouts = 0;
            return Ok(());
        }
        st.timeouts += 1;
        if st.timeouts < MAX_TIMEOUTS {
            return Ok(());
        }
        st.process = None;
        st.loaded = None;
        let m = format!(
            "gave up after {} timeouts in a row ({:.3} s each; the last: {}); check the tracker, or raise its timeout with `external?timeout=SECS:…`",
            st.timeouts,
            self.opts.timeout.as_secs_f64(),
            why.map_or("no answer", String::as_str)
        );
        st.gave_up = Some(m.clone());
        Err(self.err(m))
    }

    /// The reason this tracker was given up (timeouts in a row), if it was.
    fn given_up(&self) -> Option<String> {
        self.lock().gave_up.clone()
    }

    /// The rig file of (rig, θ): written on first use, kept for the `rig_cache` latest keys.
    fn rig_path(&self, st: &mut State, key: u64, rig: &dyn Rig, theta: &[f64]) -> Result<PathBuf> {
        if let Some(i) = st.rigs.iter().position(|(k, _)| *k == key) {
            let e = st.rigs.remove(i);
            if e.1.exists() {
                let p = e.1.clone();
                st.rigs.push(e);
                return Ok(p);
            }
        }
        let file = export_rig(rig, theta).map_err(|e| self.err(e.to_string()))?;
        let path = self.dir.0.join(format!("rig-{key:016x}.rig"));
        file.save(&path)?;
        st.rigs.push((key, path.clone()));
        while st.rigs.len() > self.opts.rig_cache.max(1) {
            let (_, old) = st.rigs.remove(0);
            let _ = std::fs::remove_file(old);
        }
        Ok(path)
    }

    /// Makes sure the running process has the rig of `key` loaded (JSON-lines mode).
    fn ensure_rig(&self, st: &mut State, key: u64, rig: &dyn Rig, theta: &[f64]) -> Result<()> {
        if let Some(m) = &st.gave_up {
            return Err(self.err(m.clone()));
        }
        let path = self.rig_path(st, key, rig, theta)?;
        if st.process.is_some() && st.loaded == Some(key) {
            return Ok(());
        }
        if st.process.is_none() {
            st.loaded = None;
            st.process = Some(self.spawn()?);
        }
        self.request(st, &protocol::rig(&path))?;
        st.loaded = Some(key);
        Ok(())
    }

    /// Runs the one-shot command for one batch.
    fn run_oneshot(&self, st: &mut State, args: &[(&str, &Path)]) -> Result<()> {
        if let Some(m) = &st.gave_up {
            return Err(self.err(m.clone()));
        }
        let r = process::run_once(&self.argv, args, self.opts.timeout);
        let timed_out = matches!(&r, Err((_, true)));
        let why = r.as_ref().err().map(|(m, _)| m.clone());
        self.count_timeout(st, timed_out, why.as_ref())?;
        r.map_err(|(m, _)| self.err(m))
    }

    fn track_batch(
        &self,
        key: u64,
        rig: &dyn Rig,
        theta: &[f64],
        reqs: &[TrackRequest],
    ) -> Result<Vec<TrackResult>> {
        if reqs.is_empty() {
            return Ok(Vec::new());
        }
        let (f, m, n) = (reqs.len(), rig.n_outputs(), rig.n_controls());
        let protocol::Batch { frames, warm, free } = protocol::Batch::encode(rig, reqs)?;
        let frames_path = self.temp_path("frames", "npy");
        let out_path = self.temp_path("controls", "npy");
        let warm_path = warm.as_ref().map(|_| self.temp_path("warm", "npy"));
        let free_path = free.as_ref().map(|_| self.temp_path("free", "npy"));
        let cleanup = [
            Some(frames_path.clone()),
            Some(out_path.clone()),
            warm_path.clone(),
            free_path.clone(),
        ];
        let result = (|| {
            write_npy_f64(&frames_path, &[f, m], &frames)?;
            if let (Some(p), Some(w)) = (&warm_path, &warm) {
                write_npy_f64(p, &[f, n], w)?;
            }
            if let (Some(p), Some(x)) = (&free_path, &free) {
                write_npy_f64(p, &[f, n], x)?;
            }
            let mut st = self.lock();
            match self.opts.mode {
                Mode::JsonLines => {
                    self.ensure_rig(&mut st, key, rig, theta)?;
                    let msg = protocol::track(&frames_path, &out_path, &warm_path, &free_path);
                    self.request(&mut st, &msg)?;
                }
                Mode::OneShot => {
                    // The lock is held for the run, so no other caller evicts the rig file.
                    let rig_path = self.rig_path(&mut st, key, rig, theta)?;
                    let args = protocol::oneshot_args(
                        &rig_path,
                        &frames_path,
                        &out_path,
                        &warm_path,
                        &free_path,
                    );
                    self.run_oneshot(&mut st, &args)?;
                }
            }
            drop(st);
            self.read_controls(rig, &out_path, f, n)
        })();
        for p in cleanup.iter().flatten() {
            let _ = std::fs::remove_file(p);
        }
        let controls = result?;
        Ok(controls
            .chunks(n.max(1))
            .take(f)
            .zip(reqs)
            .map(|(c, r)| TrackResult {
                controls: c.to_vec(),
                converged: true,
                iterations: 0,
                objective: f64::NAN,
                residual: residual(rig, c, theta, r.target).0,
                kkt: f64::NAN,
                state: Vec::new(),
            })
            .collect())
    }

    /// Reads and validates the (F, n) controls the tracker wrote.
    fn read_controls(&self, rig: &dyn Rig, path: &Path, f: usize, n: usize) -> Result<Vec<f64>> {
        if !path.exists() {
            return Err(self.err(format!(
                "answered ok but wrote no controls to {}",
                path.display()
            )));
        }
        let a = read_array(path, None)
            .map_err(|e| self.err(format!("wrote an unreadable controls file: {e}")))?;
        check_controls(a, f, n, rig.bounds(), rig.control_names()).map_err(|m| self.err(m))
    }
}

impl Drop for ExternalTracker {
    fn drop(&mut self) {
        let st = self.state.get_mut().unwrap_or_else(|e| e.into_inner());
        if let Some(p) = st.process.take() {
            p.close();
        }
    }
}

/// The key of a (rig, θ) pair: framework, sizes, names, bounds, θ and the rest geometry
/// R(0; θ) (which tells apart rigs of equal structure but different data).
fn rig_key(rig: &dyn Rig, theta: &[f64]) -> u64 {
    let mut h = DefaultHasher::new();
    rig.framework().hash(&mut h);
    rig.n_outputs().hash(&mut h);
    rig.control_names().hash(&mut h);
    for (lo, hi) in rig.bounds() {
        lo.to_bits().hash(&mut h);
        hi.to_bits().hash(&mut h);
    }
    for t in theta {
        t.to_bits().hash(&mut h);
    }
    for v in rig.eval(&vec![0.0; rig.n_controls()], theta) {
        v.to_bits().hash(&mut h);
    }
    h.finish()
}

struct Prepared<'a> {
    tracker: &'a ExternalTracker,
    rig: &'a dyn Rig,
    theta: &'a [f64],
    key: u64,
}

impl Tracker for ExternalTracker {
    fn name(&self) -> String {
        match self.opts.mode {
            Mode::JsonLines => format!("external:{}", self.command),
            Mode::OneShot => format!("external-oneshot:{}", self.command),
        }
    }
    fn differentiability(&self) -> Differentiability {
        Differentiability::BlackBox
    }
    fn prepare<'a>(
        &'a self,
        rig: &'a dyn Rig,
        theta: &'a [f64],
    ) -> Result<Box<dyn PreparedTracker + 'a>> {
        if theta.len() != rig.n_params() {
            return Err(Error::shape(
                "tracking parameters θ_T",
                rig.n_params(),
                theta.len(),
            ));
        }
        let key = rig_key(rig, theta);
        let mut st = self.lock();
        match self.opts.mode {
            Mode::JsonLines => self.ensure_rig(&mut st, key, rig, theta)?,
            Mode::OneShot => {
                self.rig_path(&mut st, key, rig, theta)?;
            }
        }
        Ok(Box::new(Prepared {
            tracker: self,
            rig,
            theta,
            key,
        }))
    }
}

impl PreparedTracker for Prepared<'_> {
    fn rig(&self) -> &dyn Rig {
        self.rig
    }
    fn theta(&self) -> &[f64] {
        self.theta
    }
    fn track(&self, req: &TrackRequest) -> Result<TrackResult> {
        let mut out = self.track_many(std::slice::from_ref(req))?;
        Ok(out.remove(0))
    }
    fn given_up(&self) -> Option<String> {
        self.tracker
            .given_up()
            .map(|m| self.tracker.err(m).to_string())
    }
    /// One batch: one `track` request (JSON lines) or one process run (one shot).
    fn track_many(&self, reqs: &[TrackRequest]) -> Result<Vec<TrackResult>> {
        for r in reqs {
            super::no_prior("external", r)?;
        }
        self.tracker
            .track_batch(self.key, self.rig, self.theta, reqs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_command_is_an_external_error() {
        let rig = crate::io::rigfile::tests::small_rig();
        let t = ExternalTracker::new(
            "/nonexistent/facecal-tracker-xyz",
            ExternalOptions::default(),
        )
        .unwrap();
        let theta = rig.params().to_vec();
        let e = t.prepare(&rig, &theta).err().unwrap();
        assert!(matches!(e, Error::External { .. }), "{e}");
        assert!(e.to_string().contains("could not start"), "{e}");
    }
}
