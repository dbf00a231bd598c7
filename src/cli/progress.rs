//! Progress on stderr: `indicatif` bars and spinners, drawn only on a terminal, never with
//! `--json`, and replaced by plain log lines when the log level shows `info` (`--log info`).
//!
//! The library reports its steps as `tracing::info!` events (e.g. "calibration: prior on the
//! shapes"). One subscriber ([`init_logging`]) routes them two ways: the user's log filter
//! prints them as plain lines (`--log info`), and [`StepsToBar`] shows the latest one as the
//! message of the command's current bar ([`steps`], [`follow_steps`]). Log lines written while
//! a bar is drawn suspend the bar, so the two never garble each other.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::Layer;

/// Set when the log filter prints `info` lines: bars stay hidden, the lines are the progress.
static PLAIN: AtomicBool = AtomicBool::new(false);

/// The bar that shows the library's steps (and that log lines suspend).
static CURRENT: Mutex<Option<ProgressBar>> = Mutex::new(None);

fn current() -> Option<ProgressBar> {
    CURRENT.lock().ok().and_then(|c| c.clone())
}

/// Installs the logger: `filter` (`--log`, or `RUST_LOG` when set) for the printed lines, and
/// the library's `info` steps for the bars.
pub fn init_logging(filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(filter));
    let hint =
        <tracing_subscriber::EnvFilter as Layer<tracing_subscriber::Registry>>::max_level_hint(
            &filter,
        );
    PLAIN.store(
        hint.is_none_or(|h| h >= tracing::level_filters::LevelFilter::INFO),
        Ordering::Relaxed,
    );
    let steps =
        tracing_subscriber::filter::Targets::new().with_target("facecal", tracing::Level::INFO);
    let _ = tracing_subscriber::registry()
        .with(
            tracing_subscriber::fmt::layer()
                .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
                .with_writer(|| BarAwareStderr(Vec::new()))
                .with_filter(filter),
        )
        .with(StepsToBar.with_filter(steps))
        .try_init();
}

/// Whether bars are off because the log lines show the progress.
pub fn plain() -> bool {
    PLAIN.load(Ordering::Relaxed)
}

/// A progress bar of `len` steps on stderr with an `indicatif` template; hidden when `quiet`
/// (`--json`), in plain-log mode, and (by indicatif) when stderr is not a terminal.
pub fn bar(len: u64, template: &str, quiet: bool) -> ProgressBar {
    drawn(Some(len), template, quiet)
}

/// A bar (`len` steps) or a spinner (None) with `template`, ticking; hidden when `quiet` or
/// in plain-log mode.
fn drawn(len: Option<u64>, template: &str, quiet: bool) -> ProgressBar {
    if quiet || plain() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::with_draw_target(len, ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.enable_steady_tick(std::time::Duration::from_millis(250));
    bar
}

/// A bar that clears itself when dropped (also when its command returns an error).
pub struct Cleared(pub ProgressBar);

impl std::ops::Deref for Cleared {
    type Target = ProgressBar;
    fn deref(&self) -> &ProgressBar {
        &self.0
    }
}

impl Drop for Cleared {
    fn drop(&mut self) {
        self.0.finish_and_clear();
    }
}

/// A spinner that shows the library's steps as they come (`what` until the first), with the
/// elapsed time; cleared when dropped. Messages name their step ("calibration: …").
pub fn steps(what: &str, quiet: bool) -> Cleared {
    let bar = drawn(None, "{spinner} {msg} ({elapsed})", quiet);
    bar.set_message(what.to_string());
    follow_steps(&bar);
    Cleared(bar)
}

/// Makes `bar` the one that shows the library's steps as its message (until the next call).
pub fn follow_steps(bar: &ProgressBar) {
    if let Ok(mut c) = CURRENT.lock() {
        *c = Some(bar.clone());
    }
}

/// Runs `write` (a write to stderr) with the current bar, if drawn, taken off the screen.
fn with_bar_suspended(write: impl FnOnce()) {
    match current() {
        Some(b) if !b.is_hidden() && !b.is_finished() => b.suspend(write),
        _ => write(),
    }
}

/// Prints a line on stderr without garbling the current bar.
pub fn eprint_line(line: &str) {
    with_bar_suspended(|| {
        let _ = writeln!(std::io::stderr(), "{line}");
    });
}

/// A log line, written to stderr in one piece with the current bar suspended.
struct BarAwareStderr(Vec<u8>);

impl Write for BarAwareStderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for BarAwareStderr {
    fn drop(&mut self) {
        with_bar_suspended(|| {
            let _ = std::io::stderr().write_all(&self.0);
        });
    }
}

/// Shows every `info` event of the library as the current bar's message.
struct StepsToBar;

struct Message(String);

impl tracing::field::Visit for Message {
    fn record_str(&mut self, field: &tracing::field::Field, value: &str) {
        if field.name() == "message" {
            self.0 = value.to_string();
        }
    }
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}

impl<S: tracing::Subscriber> Layer<S> for StepsToBar {
    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        if *event.metadata().level() != tracing::Level::INFO {
            return;
        }
        let Some(bar) = current() else { return };
        if bar.is_hidden() {
            return;
        }
        let mut m = Message(String::new());
        event.record(&mut m);
        bar.set_message(m.0);
    }
}
