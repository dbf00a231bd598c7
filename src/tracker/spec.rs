//! Trackers chosen by a short text spec (for the CLI's `--tracker`):
//!
//! | spec | tracker |
//! |---|---|
//! | `bounded` | [`BoundedTracker::default`] |
//! | `bounded?l1=W&debias=1` | the bounded tracker with L1 weight W (default 1e-4, at length scale 1); `debias=1`: the L1 picks the active controls, their values come without it |
//! | `lbfgs` | [`LbfgsTracker::default`] |
//! | `external:CMD` | [`ExternalTracker`] speaking JSON lines with the long-lived process `CMD` |
//! | `external-oneshot:CMD` | [`ExternalTracker`] running `CMD --rig … --frames … --out …` per batch |
//!
//! External specs take options between the kind and the colon, `?key=value&…`:
//! `timeout=SECS` (per-request timeout, default 60) and `cache=N` (rig files kept, default 8),
//! e.g. `external?timeout=5:./my-tracker --fast`. `CMD` is split like a shell command line
//! ([`split_command`](super::external::split_command)); everything after the first colon is
//! the command, so it may itself contain colons.

use super::bounded::{BoundedOptions, BoundedTracker};
use super::external::{ExternalOptions, ExternalTracker, Mode};
use super::lbfgs::LbfgsTracker;
use super::Tracker;
use crate::error::{Error, Result};
use std::time::Duration;

/// The spec forms [`tracker_from_spec`] accepts, for error messages and help texts.
pub const SPEC_CHOICES: &str =
    "bounded[?l1=W&debias=1], lbfgs, external[?timeout=SECS&cache=N]:CMD, external-oneshot[?timeout=SECS&cache=N]:CMD";

/// The tracker of a spec (see the module docs).
pub fn tracker_from_spec(spec: &str) -> Result<Box<dyn Tracker>> {
    let spec = spec.trim();
    match spec {
        "bounded" => return Ok(Box::new(BoundedTracker::default())),
        "lbfgs" => return Ok(Box::new(LbfgsTracker::default())),
        _ => {}
    }
    if let Some(q) = spec.strip_prefix("bounded?") {
        return Ok(Box::new(bounded_from_query(spec, q)?));
    }
    let unknown = || {
        Error::invalid(format!(
            "unknown tracker `{spec}`; expected one of: {SPEC_CHOICES}"
        ))
    };
    let Some((head, cmd)) = spec.split_once(':') else {
        return Err(unknown());
    };
    let (kind, query) = match head.split_once('?') {
        Some((k, q)) => (k, Some(q)),
        None => (head, None),
    };
    let mode = match kind {
        "external" => Mode::JsonLines,
        "external-oneshot" => Mode::OneShot,
        _ => return Err(unknown()),
    };
    let mut opts = ExternalOptions {
        mode,
        ..ExternalOptions::default()
    };
    for (k, v) in query_pairs(spec, query.unwrap_or(""))? {
        match k {
            "timeout" => {
                let secs: f64 = v
                    .parse()
                    .ok()
                    .filter(|s: &f64| s.is_finite() && *s > 0.0)
                    .ok_or_else(|| {
                        Error::invalid(format!(
                            "tracker `{spec}`: timeout `{v}` is not a positive number of seconds"
                        ))
                    })?;
                if !(1e-3..=MAX_TIMEOUT_SECS).contains(&secs) {
                    return Err(Error::invalid(format!(
                        "tracker `{spec}`: timeout `{v}` s is outside 0.001 to {MAX_TIMEOUT_SECS} s (one day)"
                    )));
                }
                opts.timeout = Duration::try_from_secs_f64(secs)
                    .map_err(|e| Error::invalid(format!("tracker `{spec}`: timeout `{v}`: {e}")))?;
            }
            "cache" => {
                opts.rig_cache = v.parse().ok().filter(|n| *n >= 1).ok_or_else(|| {
                    Error::invalid(format!(
                        "tracker `{spec}`: cache `{v}` is not a positive whole number"
                    ))
                })?;
            }
            _ => {
                return Err(Error::invalid(format!(
                    "tracker `{spec}`: unknown option `{k}`; expected timeout=SECS or cache=N"
                )))
            }
        }
    }
    if cmd.trim().is_empty() {
        return Err(Error::invalid(format!(
            "tracker `{spec}`: no command after `{kind}:`"
        )));
    }
    Ok(Box::new(ExternalTracker::new(cmd, opts)?))
}

/// The longest per-request timeout of an external tracker spec (one day).
pub const MAX_TIMEOUT_SECS: f64 = 86_400.0;

/// The `key=value` pairs of a spec's `?…` part, separated by `&` (a key without `=` has the
/// value ""); a key given twice is an error (which one would win is a guess).
fn query_pairs<'q>(spec: &str, query: &'q str) -> Result<Vec<(&'q str, &'q str)>> {
    let pairs: Vec<(&str, &str)> = query
        .split('&')
        .filter(|s| !s.is_empty())
        .map(|kv| kv.split_once('=').unwrap_or((kv, "")))
        .collect();
    for (i, (k, _)) in pairs.iter().enumerate() {
        if pairs[..i].iter().any(|(j, _)| j == k) {
            return Err(Error::invalid(format!(
                "tracker `{spec}`: option `{k}` is given twice; give each option once"
            )));
        }
    }
    Ok(pairs)
}

/// The `--tracker` spec of bounded tracker options (L1 weight and debiasing; the other
/// options are the defaults).
pub fn bounded_spec(o: &BoundedOptions) -> String {
    let mut s = format!("bounded?l1={}", o.l1);
    if o.debias {
        s.push_str("&debias=1");
    }
    s
}

/// `bounded?l1=W`: the bounded tracker with L1 weight W (at length scale 1, scaled like the
/// default; `crate::rig::units`).
fn bounded_from_query(spec: &str, query: &str) -> Result<BoundedTracker> {
    let mut t = BoundedTracker::default();
    for (k, v) in query_pairs(spec, query)? {
        match k {
            "l1" => {
                t.opts.l1 = v
                    .parse()
                    .ok()
                    .filter(|w: &f64| w.is_finite() && *w >= 0.0)
                    .ok_or_else(|| {
                        Error::invalid(format!("tracker `{spec}`: l1 `{v}` is not a number ≥ 0"))
                    })?;
            }
            "debias" => {
                t.opts.debias = match v {
                    "1" | "true" | "yes" => true,
                    "0" | "false" | "no" => false,
                    _ => {
                        return Err(Error::invalid(format!(
                        "tracker `{spec}`: debias `{v}` is not one of 1, 0, true, false, yes, no"
                    )))
                    }
                };
            }
            _ => {
                return Err(Error::invalid(format!(
                    "tracker `{spec}`: unknown option `{k}`; expected l1=W or debias=1"
                )))
            }
        }
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_map_to_trackers() {
        assert_eq!(tracker_from_spec("bounded").unwrap().name(), "bounded");
        assert!(tracker_from_spec("lbfgs").is_ok());
        let t = tracker_from_spec("external?timeout=2.5&cache=3:my-tracker --a 'b:c'").unwrap();
        assert_eq!(t.name(), "external:my-tracker --a 'b:c'");
        assert_eq!(
            t.differentiability(),
            crate::tracker::Differentiability::BlackBox
        );
        assert_eq!(
            tracker_from_spec("bounded?l1=1e-5").unwrap().name(),
            "bounded"
        );
        assert_eq!(
            bounded_from_query("bounded?l1=1e-5", "l1=1e-5")
                .unwrap()
                .opts
                .l1,
            1e-5
        );
        let t = bounded_from_query("q", "l1=3e-5&debias=1").unwrap();
        assert!(t.opts.debias && t.opts.l1 == 3e-5);
        // What `calibrate` records reads back as it was chosen.
        let chosen = crate::tracker::bounded::BoundedOptions {
            l1: 3e-5,
            debias: true,
            ..Default::default()
        };
        let spec = bounded_spec(&chosen);
        let back = bounded_from_query(&spec, spec.split_once('?').unwrap().1).unwrap();
        assert_eq!((back.opts.l1, back.opts.debias), (3e-5, true));
        assert!(!bounded_from_query("q", "debias=0").unwrap().opts.debias);
        let t = tracker_from_spec("external-oneshot:x").unwrap();
        assert_eq!(t.name(), "external-oneshot:x");
        for (bad, says) in [
            ("nope", "expected one of: bounded[?l1=W&debias=1], lbfgs"),
            ("external:", "no command"),
            ("external?timeout=0:x", "positive number"),
            ("external?timeout=abc:x", "positive number"),
            ("external?timeout=1e30:x", "one day"),
            ("external?timeout=1e-9:x", "outside 0.001"),
            ("bounded?l1=1e-4&l1=1", "given twice"),
            ("external?cache=2&cache=3:x", "given twice"),
            ("external?speed=1:x", "unknown option `speed`"),
            ("internal:x", "unknown tracker"),
            ("bounded?l1=-1", "not a number ≥ 0"),
            ("bounded?l2=1", "unknown option `l2`"),
            ("bounded?debias=maybe", "debias `maybe` is not one of"),
            ("external:'x", "unterminated"),
        ] {
            let e = tracker_from_spec(bad).err().unwrap().to_string();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }
}
