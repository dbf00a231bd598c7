//! Simon-Says captures by a performer: its true geometry of each expression, with the
//! mistakes it makes ([`super::mistakes`]), capture noise and head motion.

use super::mistakes::{draw_mistakes, Mistake};
use super::performer::{Performer, SynthOptions};
use super::{face_size, gaussian};
use crate::expressions::ResolvedSet;
use crate::linalg;
use crate::rig::{Rig, RigExt};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Simon-Says captures of `set` by the performer: noise, head motion, optional mistakes.
pub fn captures(
    rig: &dyn Rig,
    p: &Performer,
    set: &ResolvedSet,
    o: &SynthOptions,
) -> (Vec<Vec<f64>>, Vec<Mistake>) {
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed.wrapping_add(1000));
    let np = rig.n_points();
    let is_vertices = rig.n_outputs() == 3 * np;
    let rest = rig.rest(rig.params());
    let size = if is_vertices { face_size(&rest) } else { 1.0 };
    let mistakes = draw_mistakes(rig, set, &o.mistakes, &mut rng);
    let zero = vec![0.0; rig.n_controls()];
    let neutral = p.geometry(rig, &zero);
    let caps = set
        .expressions
        .iter()
        .map(|e| {
            let mut c = e.controls.clone();
            let mut factor = 1.0;
            for m in mistakes.iter().filter(|m| m.expression == e.name) {
                if !m.adds_control() {
                    factor = m.value;
                } else if let Some(j) = rig.control_index(&m.control) {
                    c[j] = m.value;
                }
            }
            let mut v = p.geometry(rig, &c);
            if factor != 1.0 {
                for (x, n) in v.iter_mut().zip(&neutral) {
                    *x = n + factor * (*x - n);
                }
            }
            for x in v.iter_mut() {
                *x += o.noise * gaussian(&mut rng);
            }
            if is_vertices && (o.head_rotation_deg > 0.0 || o.head_translation > 0.0) {
                v = random_rigid(&v, &mut rng, o.head_rotation_deg, o.head_translation * size);
            }
            v
        })
        .collect();
    (caps, mistakes)
}

fn random_rigid(v: &[f64], rng: &mut ChaCha8Rng, max_deg: f64, max_t: f64) -> Vec<f64> {
    let ax: Vec<f64> = (0..3).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let nrm = linalg::norm(&ax).max(1e-12);
    let (x, y, z) = (ax[0] / nrm, ax[1] / nrm, ax[2] / nrm);
    let a = rng.gen_range(-max_deg..=max_deg).to_radians();
    let (s, c) = a.sin_cos();
    let r = [
        [
            c + x * x * (1.0 - c),
            x * y * (1.0 - c) - z * s,
            x * z * (1.0 - c) + y * s,
        ],
        [
            y * x * (1.0 - c) + z * s,
            c + y * y * (1.0 - c),
            y * z * (1.0 - c) - x * s,
        ],
        [
            z * x * (1.0 - c) - y * s,
            z * y * (1.0 - c) + x * s,
            c + z * z * (1.0 - c),
        ],
    ];
    let t: Vec<f64> = (0..3).map(|_| rng.gen_range(-max_t..=max_t)).collect();
    let mut out = vec![0.0; v.len()];
    for p in 0..v.len() / 3 {
        for i in 0..3 {
            out[3 * p + i] = t[i] + (0..3).map(|j| r[i][j] * v[3 * p + j]).sum::<f64>();
        }
    }
    out
}
