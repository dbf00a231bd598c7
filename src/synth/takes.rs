//! Performances with ground-truth controls: a range of motion over the expression set,
//! speech, and single controls one to four at a time; and their geometry.

use super::gaussian;
use super::performer::Performer;
use crate::expressions::{region_of_control, ResolvedSet};
use crate::rig::{Rig, RigExt};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A range-of-motion performance: every expression at other strengths (ramps to 0.4, 0.7 and
/// 1.0) and pairwise mixes; returns ground-truth controls per frame.
pub fn range_of_motion(set: &ResolvedSet, seed: u64, frames_per_ramp: usize) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(2000));
    let active: Vec<&Vec<f64>> = set
        .expressions
        .iter()
        .map(|e| &e.controls)
        .filter(|c| c.iter().any(|v| *v != 0.0))
        .collect();
    let mut frames = Vec::new();
    let ramp = |target: &[f64], frames: &mut Vec<Vec<f64>>| {
        let k = frames_per_ramp.max(2);
        for f in 0..k {
            let t = (std::f64::consts::PI * f as f64 / (k - 1) as f64).sin();
            frames.push(target.iter().map(|v| (v * t).clamp(0.0, 1.0)).collect());
        }
    };
    for c in &active {
        let s: f64 = [0.4, 0.7, 1.0][rng.gen_range(0..3)];
        let target: Vec<f64> = c.iter().map(|v| v * s).collect();
        ramp(&target, &mut frames);
    }
    for _ in 0..active.len() {
        let a = active[rng.gen_range(0..active.len())];
        let b = active[rng.gen_range(0..active.len())];
        let (sa, sb) = (rng.gen_range(0.3..0.8), rng.gen_range(0.3..0.8));
        let target: Vec<f64> = a
            .iter()
            .zip(b.iter())
            .map(|(x, y)| (x * sa + y * sb).min(1.0))
            .collect();
        ramp(&target, &mut frames);
    }
    frames
}

/// A pangram-like speech sequence: smooth trajectories of jaw and lip controls through
/// phoneme-like keyframes (one to three mouth/jaw controls each), eased between keys.
pub fn speech(rig: &dyn Rig, seed: u64, n_frames: usize) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(3000));
    let n = rig.n_controls();
    let mouth: Vec<usize> = (0..n)
        .filter(|&j| matches!(region_of_control(&rig.control_names()[j]), "mouth" | "jaw"))
        .collect();
    let pool = if mouth.is_empty() {
        (0..n).collect::<Vec<_>>()
    } else {
        mouth
    };
    let key_every = 6usize;
    let n_keys = n_frames / key_every + 2;
    let keys: Vec<Vec<f64>> = (0..n_keys)
        .map(|_| {
            let mut c = vec![0.0; n];
            for _ in 0..rng.gen_range(1..=3) {
                let j = pool[rng.gen_range(0..pool.len())];
                c[j] = rng.gen_range(0.2..0.8);
            }
            c
        })
        .collect();
    (0..n_frames)
        .map(|f| {
            let k = f / key_every;
            let t = (f % key_every) as f64 / key_every as f64;
            let s = t * t * (3.0 - 2.0 * t);
            (0..n)
                .map(|j| (1.0 - s) * keys[k][j] + s * keys[k + 1][j])
                .collect()
        })
        .collect()
}

/// Geometry of a performance: the performer's true geometry of each frame of `controls`, in
/// the rig frame (no head motion), with Gaussian noise of standard deviation `noise` drawn
/// from a stream seeded by `seed` (frames are computed in parallel, noise added in order, so
/// the result is the same for any thread count).
pub fn perform(
    rig: &dyn Rig,
    p: &Performer,
    controls: &[Vec<f64>],
    noise: f64,
    seed: u64,
) -> Vec<Vec<f64>> {
    use rayon::prelude::*;
    let mut frames: Vec<Vec<f64>> = controls.par_iter().map(|c| p.geometry(rig, c)).collect();
    if noise > 0.0 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for f in frames.iter_mut() {
            for x in f.iter_mut() {
                *x += noise * gaussian(&mut rng);
            }
        }
    }
    frames
}

/// A take of single controls, one to four at a time: blocks of 12 frames, each ramping 1-4
/// distinct controls of those the expression set asks for (every control when it asks for
/// none) independently to strengths in [0.3, 1] and back (a sine ramp); `n_frames` frames.
/// Unlike the range of motion it does not follow the set's expressions: a one-sided shape
/// appears alone although `arkit` asks for both sides together.
pub fn single_controls(set: &ResolvedSet, seed: u64, n_frames: usize) -> Vec<Vec<f64>> {
    const BLOCK: usize = 12;
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(7000));
    let n = set.expressions.first().map_or(0, |e| e.controls.len());
    let mut pool: Vec<usize> = (0..n)
        .filter(|&j| set.expressions.iter().any(|e| e.controls[j] != 0.0))
        .collect();
    if pool.is_empty() {
        pool = (0..n).collect();
    }
    let mut frames = Vec::with_capacity(n_frames);
    while frames.len() < n_frames {
        let mut target = vec![0.0; n];
        let k = rng.gen_range(1..=4usize).min(pool.len());
        for t in 0..k {
            let s = rng.gen_range(t..pool.len());
            pool.swap(t, s);
            target[pool[t]] = rng.gen_range(0.3..=1.0);
        }
        for f in 0..BLOCK {
            if frames.len() == n_frames {
                break;
            }
            let w = (std::f64::consts::PI * (f + 1) as f64 / (BLOCK + 1) as f64).sin();
            frames.push(target.iter().map(|v| v * w).collect());
        }
    }
    frames
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expressions::ExpressionSet;

    /// The single-controls take: 1-4 controls at a time, each one the set asks for, within
    /// [0, 1], and every frame of a block the same controls.
    #[test]
    fn single_controls_move_one_to_four_asked_for_controls_at_a_time() {
        let rig = crate::rig::demo::demo_rig();
        let set = ExpressionSet::load("arkit").unwrap().resolve(&rig).unwrap();
        let frames = single_controls(&set, 3, 240);
        assert_eq!(frames.len(), 240);
        let asked: Vec<bool> = (0..rig.n_controls())
            .map(|j| set.expressions.iter().any(|e| e.controls[j] != 0.0))
            .collect();
        let mut seen = std::collections::BTreeSet::new();
        for (f, c) in frames.iter().enumerate() {
            let active: Vec<usize> = (0..c.len()).filter(|&j| c[j] != 0.0).collect();
            assert!((1..=4).contains(&active.len()), "frame {f}: {active:?}");
            for &j in &active {
                assert!(asked[j] && (0.0..=1.0).contains(&c[j]));
                seen.insert(j);
            }
            if f % 12 != 0 {
                let before: Vec<usize> =
                    (0..c.len()).filter(|&j| frames[f - 1][j] != 0.0).collect();
                assert_eq!(before, active, "frame {f}");
            }
        }
        assert!(seen.len() > 20, "only {} controls appear", seen.len());
    }
}
