//! Running a black-box tracker process: splitting its command line, spawning it with piped
//! stdin/stdout/stderr, reading its answer lines (bounded), the last lines of its stderr for
//! error messages, timeouts and reaping, and its private temporary directory. What the
//! messages say is [`super::protocol`]'s.

use crate::error::{Error, Result};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::protocol::{parse_answer, MAX_LINE_BYTES, PROTOCOL_VERSION};

/// Bytes of the process's stderr kept for error messages.
const STDERR_KEEP: usize = 4096;
/// Lines of stderr quoted in an error message.
const STDERR_LINES: usize = 20;

/// How long to wait for the rest of a dead process's stderr.
pub(super) const WAIT: Duration = Duration::from_millis(300);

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
pub(super) struct TempDir(pub(super) PathBuf);

impl TempDir {
    pub(super) fn new() -> Result<Self> {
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
pub(super) struct StderrTail {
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
    pub(super) fn text(&self, wait: Duration) -> String {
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
pub(super) struct Process {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: Receiver<std::io::Result<String>>,
    pub(super) stderr: Arc<StderrTail>,
    /// The id of the next request (`hello` is 0); every answer must echo its request's.
    next_id: u64,
    /// Whether the last failed exchange was a timeout.
    pub(super) timed_out: bool,
    /// Whether the last failed exchange broke the request ids (an answer without its id, or a
    /// second answer): a tracker that does this cannot be trusted with more frames.
    pub(super) broke_ids: bool,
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
    /// Starts `argv` with piped stdin, stdout (read line by line, bounded by
    /// [`MAX_LINE_BYTES`], on a reader thread) and stderr (its tail kept).
    pub(super) fn start(argv: &[String]) -> std::result::Result<Process, String> {
        let mut child = Command::new(&argv[0])
            .args(&argv[1..])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| format!("could not start `{}`: {e}", argv[0]))?;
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
        Ok(Process {
            child,
            stdin,
            lines: rx,
            stderr,
            next_id: 0,
            timed_out: false,
            broke_ids: false,
        })
    }

    /// Closes stdin (EOF: the tracker's cue to exit) and reaps the process (killed after 1 s).
    pub(super) fn close(mut self) {
        drop(self.stdin.take());
        reap(&mut self.child, Duration::from_secs(1));
    }

    /// Sends one request line (with the next request id) and waits for the one answer line
    /// that echoes that id. `Err` means the process is no longer usable (it is killed; a
    /// timeout also sets [`Process::timed_out`]); `Ok(Err)` is a well-formed `{"ok":false}`
    /// answer. An answer without an id, or with the id of another request (a second answer
    /// to an earlier one), is a protocol error: answers must never reach the wrong frames.
    pub(super) fn exchange(
        &mut self,
        msg: &serde_json::Value,
        timeout: Duration,
    ) -> std::result::Result<std::result::Result<serde_json::Value, String>, String> {
        self.timed_out = false;
        self.broke_ids = false;
        let id = self.next_id;
        self.next_id += 1;
        let mut msg = msg.clone();
        msg["id"] = serde_json::json!(id);
        let op = msg
            .get("op")
            .and_then(|v| v.as_str())
            .unwrap_or("?")
            .to_string();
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
                Ok(Ok(l)) => {
                    let a = parse_answer(&l).map_err(|m| self.kill_with(m))?;
                    if let Err(m) = check_id(&l, id, &op) {
                        self.broke_ids = true;
                        return Err(self.kill_with(m));
                    }
                    return Ok(a);
                }
                Ok(Err(e)) => return Err(self.kill_with(format!("could not read its stdout: {e}"))),
                Err(RecvTimeoutError::Timeout) => {
                    self.timed_out = true;
                    return Err(self.kill_with(format!(
                        "no answer to `{op}` within {:.3} s (timeout); the process was killed",
                        timeout.as_secs_f64()
                    )));
                }
                Err(RecvTimeoutError::Disconnected) => {
                    let status = reap(&mut self.child, Duration::from_millis(500));
                    return Err(format!(
                        "the tracker exited before answering `{op}` ({})",
                        describe(status)
                    ));
                }
            }
        }
    }
    pub(super) fn kill_with(&mut self, m: String) -> String {
        let _ = self.child.kill();
        let _ = self.child.wait();
        m
    }
}

/// Checks that the answer `line` echoes the request id `id` of `op`.
fn check_id(line: &str, id: u64, op: &str) -> std::result::Result<(), String> {
    let short: String = line.chars().take(200).collect();
    let got = serde_json::from_str::<serde_json::Value>(line)
        .ok()
        .and_then(|v| v.get("id").cloned());
    match got.as_ref().and_then(serde_json::Value::as_u64) {
        Some(g) if g == id => Ok(()),
        Some(g) if g < id => Err(format!(
            "answered request {g} a second time while facecal waited for the answer to `{op}` (request {id}): each request takes exactly one answer (`{short}`)"
        )),
        Some(g) => Err(format!(
            "answered request {g}, which was never sent, while facecal waited for the answer to `{op}` (request {id}) (`{short}`)"
        )),
        None if got.is_some() => Err(format!(
            "answered `{op}` with an `id` that is not a whole number; expected {id} (`{short}`)"
        )),
        None => Err(format!(
            "answered `{op}` without the request's `id` ({id}); protocol version {PROTOCOL_VERSION} requires every answer to echo it (`{short}`)"
        )),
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

/// Runs `argv` followed by `args` (flag, path) once, stdin and stdout null, and waits up to
/// `timeout` for exit status 0; killed when the timeout passes.
pub(super) fn run_once(
    argv: &[String],
    args: &[(&str, &Path)],
    timeout: Duration,
) -> std::result::Result<(), (String, bool)> {
    let mut cmd = Command::new(&argv[0]);
    cmd.args(&argv[1..]);
    for (flag, p) in args {
        cmd.arg(flag).arg(p);
    }
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| (format!("could not start `{}`: {e}", argv[0]), false))?;
    let tail = StderrTail::collect(child.stderr.take().expect("piped stderr"));
    let start = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(s)) if s.success() => return Ok(()),
            Ok(Some(s)) => {
                return Err((
                    format!("failed ({}){}", describe(Some(s)), tail.text(WAIT)),
                    false,
                ))
            }
            Ok(None) if start.elapsed() < timeout => std::thread::sleep(Duration::from_millis(2)),
            Ok(None) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err((
                    format!(
                        "did not finish within {:.3} s (timeout); the process was killed{}",
                        timeout.as_secs_f64(),
                        tail.text(WAIT)
                    ),
                    true,
                ));
            }
            Err(e) => return Err((format!("could not wait for the process: {e}"), false)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn split_command_like_a_shell() {
        let w = split_command(r#"  /bin/tr --a 'b c' "d \"e\"" f\ g  "#).unwrap();
        assert_eq!(w, ["/bin/tr", "--a", "b c", "d \"e\"", "f g"]);
        assert_eq!(split_command("''").unwrap(), [""]);
        for bad in ["", "   ", "a 'b", "a \"b", "a\\"] {
            assert!(split_command(bad).is_err(), "{bad:?}");
        }
    }
}
