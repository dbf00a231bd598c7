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
//!   `{"op":"rig","path":"…/rig-….rig"}` whenever θ_T changes (a [`RigFile`] whose rig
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

use super::Tracker;
use super::{
    check_target, residual, Differentiability, PreparedTracker, TrackRequest, TrackResult,
};
use crate::error::{Error, Result};
use crate::io::npy::{read_array, write_npy_f64, Array};
use crate::io::rigfile::{AnyRig, RigFile, RigMeta};
use crate::rig::Rig;
use std::collections::hash_map::DefaultHasher;
use std::collections::VecDeque;
use std::hash::{Hash, Hasher};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The protocol version facecal speaks (sent in `hello`).
pub const PROTOCOL_VERSION: u32 = 1;
/// Default per-request timeout.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(60);
/// Bytes of the process's stderr kept for error messages.
const STDERR_KEEP: usize = 4096;
/// The longest answer line facecal reads from a JSON-lines tracker (16 MiB; one frame's
/// controls take a few kB): a tracker that writes more without a newline is stopped with an
/// error instead of filling memory.
pub const MAX_LINE_BYTES: usize = 16 << 20;
/// Lines of stderr quoted in an error message.
const STDERR_LINES: usize = 20;

/// How facecal talks to the tracker process.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// A long-lived process speaking JSON lines on stdin/stdout (spec `external:CMD`).
    JsonLines,
    /// One process per batch, arguments on the command line (spec `external-oneshot:CMD`).
    OneShot,
}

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

/// Splits a command line into words the way a POSIX shell would, without expansions:
/// whitespace separates words, `'…'` is literal, `"…"` keeps whitespace and honours `\"`, `\\`,
/// `\$` and `` \` ``, and a backslash outside quotes escapes the next character.
pub fn split_command(line: &str) -> Result<Vec<String>> {
    let mut words = Vec::new();
    let mut cur = String::new();
    let mut in_word = false;
    let mut chars = line.chars();
    let bad = |m: &str| Error::invalid(format!("external tracker command `{line}`: {m}"));
    while let Some(ch) = chars.next() {
        match ch {
            '\'' => {
                in_word = true;
                loop {
                    match chars.next() {
                        Some('\'') => break,
                        Some(c) => cur.push(c),
                        None => return Err(bad("unterminated single quote")),
                    }
                }
            }
            '"' => {
                in_word = true;
                loop {
                    match chars.next() {
                        Some('"') => break,
                        Some('\\') => match chars.next() {
                            Some(c @ ('"' | '\\' | '$' | '`')) => cur.push(c),
                            Some('\n') => {}
                            Some(c) => {
                                cur.push('\\');
                                cur.push(c);
                            }
                            None => return Err(bad("unterminated double quote")),
                        },
                        Some(c) => cur.push(c),
                        None => return Err(bad("unterminated double quote")),
                    }
                }
            }
            '\\' => {
                in_word = true;
                match chars.next() {
                    Some('\n') => {}
                    Some(c) => cur.push(c),
                    None => return Err(bad("trailing backslash")),
                }
            }
            c if c.is_whitespace() => {
                if in_word {
                    words.push(std::mem::take(&mut cur));
                    in_word = false;
                }
            }
            c => {
                in_word = true;
                cur.push(c);
            }
        }
    }
    if in_word {
        words.push(cur);
    }
    if words.is_empty() {
        return Err(bad("empty command"));
    }
    Ok(words)
}

/// A private temporary directory, removed (with its files) on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new() -> Result<Self> {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let base = std::env::temp_dir();
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        for _ in 0..100 {
            let k = COUNTER.fetch_add(1, Ordering::Relaxed);
            let p = base.join(format!(
                "facecal-external-{}-{k}-{nanos:08x}",
                std::process::id()
            ));
            match std::fs::create_dir(&p) {
                Ok(()) => return Ok(TempDir(p)),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(Error::io(p, e)),
            }
        }
        Err(Error::invalid(format!(
            "could not create a private temporary directory in {}",
            base.display()
        )))
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The last bytes a process wrote to stderr, collected by a reader thread.
#[derive(Default)]
struct StderrTail {
    bytes: Mutex<VecDeque<u8>>,
    done: AtomicBool,
}

impl StderrTail {
    fn collect(stream: impl Read + Send + 'static) -> Arc<StderrTail> {
        let tail = Arc::new(StderrTail::default());
        let t = tail.clone();
        std::thread::spawn(move || {
            let mut stream = stream;
            let mut buf = [0u8; 4096];
            loop {
                match stream.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(k) => {
                        let mut b = t.bytes.lock().unwrap_or_else(|e| e.into_inner());
                        b.extend(&buf[..k]);
                        let extra = b.len().saturating_sub(STDERR_KEEP);
                        b.drain(..extra);
                    }
                }
            }
            t.done.store(true, Ordering::Release);
        });
        tail
    }
    /// Waits (briefly) for the stream to end, then quotes its last lines.
    fn text(&self, wait: Duration) -> String {
        let start = Instant::now();
        while !self.done.load(Ordering::Acquire) && start.elapsed() < wait {
            std::thread::sleep(Duration::from_millis(5));
        }
        let b = self.bytes.lock().unwrap_or_else(|e| e.into_inner());
        let (a, c) = b.as_slices();
        let s = String::from_utf8_lossy(&[a, c].concat()).into_owned();
        let lines: Vec<&str> = s.lines().filter(|l| !l.trim().is_empty()).collect();
        if lines.is_empty() {
            return String::new();
        }
        let first = lines.len().saturating_sub(STDERR_LINES);
        format!(
            "\nstderr of the tracker (last lines):\n{}",
            lines[first..].join("\n")
        )
    }
}

/// A running JSON-lines tracker.
struct Process {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: Receiver<std::io::Result<String>>,
    stderr: Arc<StderrTail>,
}

/// Waits up to `wait` for the child to exit; kills it otherwise.
fn reap(child: &mut Child, wait: Duration) -> Option<ExitStatus> {
    let start = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(s)) => return Some(s),
            Ok(None) if start.elapsed() < wait => std::thread::sleep(Duration::from_millis(2)),
            _ => {
                let _ = child.kill();
                return child.wait().ok();
            }
        }
    }
}

fn describe(status: Option<ExitStatus>) -> String {
    match status {
        Some(s) => match s.code() {
            Some(c) => format!("exit status {c}"),
            None => format!("{s}"),
        },
        None => "unknown exit status".into(),
    }
}

impl Process {
    /// Sends one request line and waits for one answer line. `Err` means the process is no
    /// longer usable (it is killed); `Ok(Err)` is a well-formed `{"ok":false}` answer.
    fn exchange(
        &mut self,
        msg: &serde_json::Value,
        timeout: Duration,
    ) -> std::result::Result<std::result::Result<serde_json::Value, String>, String> {
        let line = format!("{msg}\n");
        let sent = match self.stdin.as_mut() {
            Some(w) => w.write_all(line.as_bytes()).and_then(|_| w.flush()),
            None => Err(std::io::Error::other("stdin closed")),
        };
        if let Err(e) = sent {
            let status = reap(&mut self.child, Duration::from_millis(500));
            return Err(format!(
                "could not send the request ({e}): the tracker exited ({})",
                describe(status)
            ));
        }
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(Ok(l)) if l.trim().is_empty() => continue,
                Ok(Ok(l)) => return parse_answer(&l).map_err(|m| self.kill_with(m)),
                Ok(Err(e)) => return Err(self.kill_with(format!("could not read its stdout: {e}"))),
                Err(RecvTimeoutError::Timeout) => {
                    return Err(self.kill_with(format!(
                        "no answer to `{}` within {:.3} s (timeout); the process was killed",
                        msg.get("op").and_then(|v| v.as_str()).unwrap_or("?"),
                        timeout.as_secs_f64()
                    )))
                }
                Err(RecvTimeoutError::Disconnected) => {
                    let status = reap(&mut self.child, Duration::from_millis(500));
                    return Err(format!(
                        "the tracker exited before answering `{}` ({})",
                        msg.get("op").and_then(|v| v.as_str()).unwrap_or("?"),
                        describe(status)
                    ));
                }
            }
        }
    }
    fn kill_with(&mut self, m: String) -> String {
        let _ = self.child.kill();
        let _ = self.child.wait();
        m
    }
}

/// Parses one answer line of the JSON-lines protocol: `{"ok":true,…}` → Ok(Ok),
/// `{"ok":false,"error":…}` → Ok(Err); anything else is `Err` with a message quoting the line.
pub fn parse_answer(
    line: &str,
) -> std::result::Result<std::result::Result<serde_json::Value, String>, String> {
    let short: String = line.chars().take(200).collect();
    let v: serde_json::Value = serde_json::from_str(line)
        .map_err(|e| format!("malformed answer (not JSON: {e}): `{short}`"))?;
    match v.get("ok").and_then(|o| o.as_bool()) {
        Some(true) => Ok(Ok(v)),
        Some(false) => Ok(Err(v
            .get("error")
            .and_then(|e| e.as_str())
            .unwrap_or("(no error message)")
            .to_string())),
        None => Err(format!(
            "malformed answer (expected an object with a boolean `ok`): `{short}`"
        )),
    }
}

struct State {
    process: Option<Process>,
    /// Key of the rig the running process has loaded.
    loaded: Option<u64>,
    /// Rig files on disk, least recently used first.
    rigs: Vec<(u64, PathBuf)>,
}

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
        let mut child = Command::new(&self.argv[0])
            .args(&self.argv[1..])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| self.err(format!("could not start `{}`: {e}", self.argv[0])))?;
        let stdin = child.stdin.take();
        let stdout = child.stdout.take().expect("piped stdout");
        let stderr = StderrTail::collect(child.stderr.take().expect("piped stderr"));
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut r = BufReader::new(stdout);
            loop {
                let line = read_line_bounded(&mut r, MAX_LINE_BYTES);
                let stop = !matches!(line, Ok(Some(_)));
                let sent = match line {
                    Ok(Some(l)) => tx.send(Ok(l)),
                    Ok(None) => break,
                    Err(e) => tx.send(Err(e)),
                };
                if sent.is_err() || stop {
                    break;
                }
            }
        });
        let mut p = Process {
            child,
            stdin,
            lines: rx,
            stderr,
        };
        let hello = serde_json::json!({"op": "hello", "version": PROTOCOL_VERSION});
        match p.exchange(&hello, self.opts.timeout) {
            Ok(Ok(v)) => {
                if let Some(ver) = v.get("version").and_then(|x| x.as_u64()) {
                    if ver != u64::from(PROTOCOL_VERSION) {
                        let _ = p.kill_with(String::new());
                        return Err(self.err(format!(
                            "speaks protocol version {ver}; facecal speaks {PROTOCOL_VERSION}"
                        )));
                    }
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
        match p.exchange(msg, self.opts.timeout) {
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
        let path = self.rig_path(st, key, rig, theta)?;
        if st.process.is_some() && st.loaded == Some(key) {
            return Ok(());
        }
        if st.process.is_none() {
            st.loaded = None;
            st.process = Some(self.spawn()?);
        }
        let msg = serde_json::json!({"op": "rig", "path": path});
        self.request(st, &msg)?;
        st.loaded = Some(key);
        Ok(())
    }

    /// Runs the one-shot command for one batch.
    fn run_oneshot(&self, args: &[(&str, &Path)]) -> Result<()> {
        let mut cmd = Command::new(&self.argv[0]);
        cmd.args(&self.argv[1..]);
        for (flag, p) in args {
            cmd.arg(flag).arg(p);
        }
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| self.err(format!("could not start `{}`: {e}", self.argv[0])))?;
        let tail = StderrTail::collect(child.stderr.take().expect("piped stderr"));
        let start = Instant::now();
        loop {
            match child.try_wait() {
                Ok(Some(s)) if s.success() => return Ok(()),
                Ok(Some(s)) => {
                    return Err(self.err(format!(
                        "failed ({}){}",
                        describe(Some(s)),
                        tail.text(WAIT)
                    )))
                }
                Ok(None) if start.elapsed() < self.opts.timeout => {
                    std::thread::sleep(Duration::from_millis(2))
                }
                Ok(None) => {
                    let _ = child.kill();
                    let _ = child.wait();
                    return Err(self.err(format!(
                        "did not finish within {:.3} s (timeout); the process was killed{}",
                        self.opts.timeout.as_secs_f64(),
                        tail.text(WAIT)
                    )));
                }
                Err(e) => return Err(self.err(format!("could not wait for the process: {e}"))),
            }
        }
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
        let mut frames = Vec::with_capacity(f * m);
        for r in reqs {
            check_target(rig, r.target)?;
            frames.extend_from_slice(r.target);
        }
        let mut warm = reqs.iter().any(|r| r.warm.is_some()).then(Vec::new);
        let mut free = reqs.iter().any(|r| r.free.is_some()).then(Vec::new);
        for r in reqs {
            if let Some(w) = warm.as_mut() {
                match r.warm {
                    Some(x) if x.len() != n => return Err(Error::shape("warm start", n, x.len())),
                    Some(x) => w.extend_from_slice(x),
                    None => w.extend(std::iter::repeat_n(f64::NAN, n)),
                }
            }
            if let Some(fr) = free.as_mut() {
                match r.free {
                    Some(x) if x.len() != n => {
                        return Err(Error::shape("decimation mask (free)", n, x.len()))
                    }
                    Some(x) => fr.extend(x.iter().map(|&b| if b { 1.0 } else { 0.0 })),
                    None => fr.extend(std::iter::repeat_n(1.0, n)),
                }
            }
        }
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
                    let msg = serde_json::json!({
                        "op": "track",
                        "frames": frames_path,
                        "out": out_path,
                        "warm": warm_path,
                        "free": free_path,
                    });
                    self.request(&mut st, &msg)?;
                }
                Mode::OneShot => {
                    // The lock is held for the run, so no other caller evicts the rig file.
                    let rig_path = self.rig_path(&mut st, key, rig, theta)?;
                    let mut args: Vec<(&str, &Path)> = vec![
                        ("--rig", &rig_path),
                        ("--frames", &frames_path),
                        ("--out", &out_path),
                    ];
                    if let Some(p) = &warm_path {
                        args.push(("--warm", p));
                    }
                    if let Some(p) = &free_path {
                        args.push(("--free", p));
                    }
                    self.run_oneshot(&args)?;
                }
            }
            self.read_controls(&out_path, f, n)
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
    fn read_controls(&self, path: &Path, f: usize, n: usize) -> Result<Vec<f64>> {
        if !path.exists() {
            return Err(self.err(format!(
                "answered ok but wrote no controls to {}",
                path.display()
            )));
        }
        let a = read_array(path, None)
            .map_err(|e| self.err(format!("wrote an unreadable controls file: {e}")))?;
        check_controls(a, f, n).map_err(|m| self.err(m))
    }
}

/// Validates the controls array a black box wrote for `f` frames of a rig with `n` controls:
/// shape (f, n), every value finite. Returns the values, or a message.
pub fn check_controls(a: Array, f: usize, n: usize) -> std::result::Result<Vec<f64>, String> {
    if a.shape != [f, n] {
        return Err(format!(
            "wrote controls of shape {:?}; expected ({f}, {n}) (frames × rig controls)",
            a.shape
        ));
    }
    if let Some(i) = a.data.iter().position(|v| !v.is_finite()) {
        return Err(format!(
            "returned a non-finite control ({}) for frame {}, control {}",
            a.data[i],
            i / n,
            i % n
        ));
    }
    Ok(a.data)
}

/// How long to wait for the rest of a dead process's stderr.
const WAIT: Duration = Duration::from_millis(300);

impl Drop for ExternalTracker {
    fn drop(&mut self) {
        let st = self.state.get_mut().unwrap_or_else(|e| e.into_inner());
        if let Some(mut p) = st.process.take() {
            drop(p.stdin.take()); // EOF: the tracker's cue to exit
            reap(&mut p.child, Duration::from_secs(1));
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

/// The tracking rig as a [`RigFile`] whose rig parameters are θ.
pub fn export_rig(rig: &dyn Rig, theta: &[f64]) -> Result<RigFile> {
    if theta.len() != rig.n_params() {
        return Err(Error::shape(
            "tracking parameters θ_T",
            rig.n_params(),
            theta.len(),
        ));
    }
    let Some(mut file) = AnyRig::from_dyn(rig) else {
        return Err(Error::invalid(format!(
            "a `{}` rig cannot be written to a .rig file for an external tracker (supported: {})",
            rig.framework(),
            crate::io::rigfile::FRAMEWORKS.join(", ")
        )));
    };
    file.as_rig_mut().set_params(theta);
    Ok(RigFile::new(file, RigMeta::default()))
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
    /// One batch: one `track` request (JSON lines) or one process run (one shot).
    fn track_many(&self, reqs: &[TrackRequest]) -> Result<Vec<TrackResult>> {
        for r in reqs {
            super::no_prior("external", r)?;
        }
        self.tracker
            .track_batch(self.key, self.rig, self.theta, reqs)
    }
}

/// One line of `r` without its newline (`None` at the end of the stream), failing with
/// `InvalidData` when the line exceeds `max` bytes (read in bounded chunks, never more).
fn read_line_bounded(r: &mut impl BufRead, max: usize) -> std::io::Result<Option<String>> {
    let mut buf = Vec::new();
    loop {
        let chunk = r.fill_buf()?;
        if chunk.is_empty() {
            return Ok((!buf.is_empty()).then(|| String::from_utf8_lossy(&buf).into_owned()));
        }
        let (take, done) = match chunk.iter().position(|&b| b == b'\n') {
            Some(k) => (k + 1, true),
            None => (chunk.len(), false),
        };
        buf.extend_from_slice(&chunk[..take]);
        r.consume(take);
        if buf.len() > max + 1 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!(
                    "an answer line longer than {max} bytes (MAX_LINE_BYTES) without a newline"
                ),
            ));
        }
        if done {
            buf.pop();
            if buf.last() == Some(&b'\r') {
                buf.pop();
            }
            return Ok(Some(String::from_utf8_lossy(&buf).into_owned()));
        }
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn answer_lines_are_bounded() {
        let mut r = std::io::Cursor::new(b"{\"a\": 1}\r\nsecond".to_vec());
        assert_eq!(
            read_line_bounded(&mut r, 64).unwrap().unwrap(),
            "{\"a\": 1}"
        );
        assert_eq!(read_line_bounded(&mut r, 64).unwrap().unwrap(), "second");
        assert!(read_line_bounded(&mut r, 64).unwrap().is_none());
        // An endless line: stopped after at most `max` (+ one buffer) bytes.
        let mut endless = std::io::BufReader::with_capacity(16, std::io::repeat(b'x'));
        let e = read_line_bounded(&mut endless, 1000).unwrap_err();
        assert!(e.to_string().contains("longer than 1000 bytes"), "{e}");
    }

    use super::*;

    #[test]
    fn split_command_like_a_shell() {
        let w = split_command(r#"  /bin/tr --a 'b c' "d \"e\"" f\ g  "#).unwrap();
        assert_eq!(w, ["/bin/tr", "--a", "b c", "d \"e\"", "f g"]);
        assert_eq!(split_command("''").unwrap(), [""]);
        for bad in ["", "   ", "a 'b", "a \"b", "a\\"] {
            assert!(split_command(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn answers_are_parsed_strictly() {
        assert!(parse_answer(r#"{"ok":true}"#).unwrap().is_ok());
        assert_eq!(
            parse_answer(r#"{"ok":false,"error":"boom"}"#)
                .unwrap()
                .unwrap_err(),
            "boom"
        );
        assert!(parse_answer("hello").unwrap_err().contains("not JSON"));
        assert!(parse_answer(r#"{"ok":1}"#)
            .unwrap_err()
            .contains("boolean `ok`"));
    }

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
