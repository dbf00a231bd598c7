//! Shared by the benches: timing fine-tuning optimiser steps alone.

use facecal::expressions::ResolvedSet;
use facecal::finetune::{finetune_with, FinetuneOptions, Progress, RunControl};
use facecal::rig::Rig;
use facecal::tracker::Tracker;
use std::time::{Duration, Instant};

/// The time of `iters` stage-`opts.stages[0]` optimiser steps alone: between the optimiser's
/// observer calls at step 0 (after c⁺, the error evaluations and the first objective
/// evaluation) and step `iters` — for `Bencher::iter_custom`.
pub fn finetune_steps(
    rig: &dyn Rig,
    theta: &[f64],
    tracker: &dyn Tracker,
    set: &ResolvedSet,
    caps: &[Vec<f64>],
    opts: &FinetuneOptions,
    iters: u64,
) -> Duration {
    let k = iters.max(1) as usize;
    let start = std::cell::Cell::new(None::<Instant>);
    let end = std::cell::Cell::new(None::<Instant>);
    let progress = |p: &Progress| {
        if p.iteration == 0 {
            start.set(Some(Instant::now()));
        }
        if p.iteration == k {
            end.set(Some(Instant::now()));
        }
    };
    let o = opts.clone().with_iterations(k);
    let ctl = RunControl {
        progress: Some(&progress),
        ..Default::default()
    };
    finetune_with(rig, theta, tracker, set, caps, &o, &ctl).expect("finetune");
    end.get().expect("k steps") - start.get().expect("step 0")
}

/// The process's peak resident memory so far in MB (Linux `VmHWM`; None elsewhere), printed by
/// the benches next to their timings (criterion measures time only).
#[allow(dead_code)]
pub fn peak_memory_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}
