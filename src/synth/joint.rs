//! The MetaHuman-scale synthetic joint rig (Section 5.1): its 174 control names and the
//! deterministic generator of a [`JointRig`] of plausible structure.

use crate::error::Result;
use crate::rig::joint::{JointControl, JointMatrix, JointRig, DOFS_PER_JOINT};
use crate::rig::Topology;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// The 174 raw controls of the MetaHuman-scale synthetic rig (Section 5.1): the first 97
/// ([`METAHUMAN_N_PRIMARY`]) are primary controls with MetaHuman-like semantic names (the
/// built-in `metahuman-semantic` expression set refers to them by name), the last 77 are
/// tweakers `tweak_<region>_<k>L/R` (plus one centre `tweak_chin_0`). Names ending in `L`/`R`
/// (also `UL`/`UR`/`DL`/`DR`) are mirror pairs, as are `…Left`/`…Right`.
#[rustfmt::skip]
pub const METAHUMAN_CONTROLS: [&str; 174] = [
    "browDownL", "browDownR", "browLateralL", "browLateralR",
    "browRaiseInL", "browRaiseInR", "browRaiseOuterL", "browRaiseOuterR",
    "eyeBlinkL", "eyeBlinkR", "eyeWidenL", "eyeWidenR",
    "eyeSquintInnerL", "eyeSquintInnerR", "eyeCheekRaiseL", "eyeCheekRaiseR",
    "eyeLookUpL", "eyeLookUpR", "eyeLookDownL", "eyeLookDownR",
    "eyeLookLeftL", "eyeLookLeftR", "eyeLookRightL", "eyeLookRightR",
    "eyeRelaxL", "eyeRelaxR", "eyeUpperLidUpL", "eyeUpperLidUpR",
    "eyeLowerLidUpL", "eyeLowerLidUpR", "eyeLowerLidDownL", "eyeLowerLidDownR",
    "noseWrinkleL", "noseWrinkleR", "noseWrinkleUpperL", "noseWrinkleUpperR",
    "noseNostrilDepressL", "noseNostrilDepressR", "noseNostrilDilateL", "noseNostrilDilateR",
    "noseNostrilCompressL", "noseNostrilCompressR", "noseNasolabialDeepenL", "noseNasolabialDeepenR",
    "cheekPuffL", "cheekPuffR", "cheekSuckL", "cheekSuckR",
    "cheekRaiseL", "cheekRaiseR", "mouthUpperLipRaiseL", "mouthUpperLipRaiseR",
    "mouthLowerLipDepressL", "mouthLowerLipDepressR", "mouthCornerPullL", "mouthCornerPullR",
    "mouthStretchL", "mouthStretchR", "mouthCornerDepressL", "mouthCornerDepressR",
    "mouthLipsPressL", "mouthLipsPressR", "mouthUpperLipBiteL", "mouthUpperLipBiteR",
    "mouthLowerLipBiteL", "mouthLowerLipBiteR", "mouthSharpCornerPullL", "mouthSharpCornerPullR",
    "mouthDimpleL", "mouthDimpleR", "mouthCornerNarrowL", "mouthCornerNarrowR",
    "mouthCornerWideL", "mouthCornerWideR", "mouthLipsPurseUL", "mouthLipsPurseUR",
    "mouthLipsPurseDL", "mouthLipsPurseDR", "mouthFunnelUL", "mouthFunnelUR",
    "mouthFunnelDL", "mouthFunnelDR", "mouthLipsTogetherUL", "mouthLipsTogetherUR",
    "mouthLipsTogetherDL", "mouthLipsTogetherDR", "mouthTowardsUL", "mouthTowardsUR",
    "mouthTowardsDL", "mouthTowardsDR", "jawOpen", "jawOpenExtreme",
    "jawLeft", "jawRight", "jawForward",
    "mouthLeft", "mouthRight", "tweak_brow_0L", "tweak_brow_0R",
    "tweak_brow_1L", "tweak_brow_1R", "tweak_brow_2L", "tweak_brow_2R",
    "tweak_brow_3L", "tweak_brow_3R", "tweak_brow_4L", "tweak_brow_4R",
    "tweak_eye_0L", "tweak_eye_0R", "tweak_eye_1L", "tweak_eye_1R",
    "tweak_eye_2L", "tweak_eye_2R", "tweak_eye_3L", "tweak_eye_3R",
    "tweak_eye_4L", "tweak_eye_4R", "tweak_eye_5L", "tweak_eye_5R",
    "tweak_eye_6L", "tweak_eye_6R", "tweak_eye_7L", "tweak_eye_7R",
    "tweak_nose_0L", "tweak_nose_0R", "tweak_nose_1L", "tweak_nose_1R",
    "tweak_nose_2L", "tweak_nose_2R", "tweak_nose_3L", "tweak_nose_3R",
    "tweak_cheek_0L", "tweak_cheek_0R", "tweak_cheek_1L", "tweak_cheek_1R",
    "tweak_cheek_2L", "tweak_cheek_2R", "tweak_cheek_3L", "tweak_cheek_3R",
    "tweak_cheek_4L", "tweak_cheek_4R", "tweak_cheek_5L", "tweak_cheek_5R",
    "tweak_lips_0L", "tweak_lips_0R", "tweak_lips_1L", "tweak_lips_1R",
    "tweak_lips_2L", "tweak_lips_2R", "tweak_lips_3L", "tweak_lips_3R",
    "tweak_lips_4L", "tweak_lips_4R", "tweak_lips_5L", "tweak_lips_5R",
    "tweak_lips_6L", "tweak_lips_6R", "tweak_lips_7L", "tweak_lips_7R",
    "tweak_lips_8L", "tweak_lips_8R", "tweak_lips_9L", "tweak_lips_9R",
    "tweak_lips_10L", "tweak_lips_10R", "tweak_lips_11L", "tweak_lips_11R",
    "tweak_jaw_0L", "tweak_jaw_0R", "tweak_jaw_1L", "tweak_jaw_1R",
    "tweak_jaw_2L", "tweak_jaw_2R", "tweak_chin_0",
];

/// Number of primary controls at the start of [`METAHUMAN_CONTROLS`] (Section 5.1: 97).
pub const METAHUMAN_N_PRIMARY: usize = 97;

/// Options of [`synth_joint_rig`].
#[derive(Clone, Debug)]
pub struct SynthJointOptions {
    /// Seed of the deterministic generator (ChaCha8).
    pub seed: u64,
    /// Raw controls (names decide region and side, see [`METAHUMAN_CONTROLS`]).
    pub controls: Vec<JointControl>,
    /// Approximate number of joints (exact for 870).
    pub n_joints: usize,
    /// Number of combination PSD controls.
    pub n_combinations: usize,
    /// Target number of nonzeros of J.
    pub target_nnz: usize,
    /// Attach a skinned face-like mesh.
    pub with_mesh: bool,
    /// Number of mesh vertices when `with_mesh`.
    pub n_vertices: usize,
}

impl SynthJointOptions {
    /// A small rig for tests: 21 controls (19 primary, 2 tweakers), ~40 joints, 10
    /// combinations, ~1,200 nonzeros, a 150-vertex mesh.
    pub fn small(seed: u64) -> Self {
        let prim = [
            "browDownL",
            "browDownR",
            "browRaiseInL",
            "browRaiseInR",
            "eyeBlinkL",
            "eyeBlinkR",
            "eyeWidenL",
            "eyeWidenR",
            "cheekPuffL",
            "cheekPuffR",
            "mouthCornerPullL",
            "mouthCornerPullR",
            "mouthStretchL",
            "mouthStretchR",
            "mouthFunnelUL",
            "mouthFunnelUR",
            "jawOpen",
            "jawLeft",
            "jawRight",
        ];
        let mut controls: Vec<JointControl> = prim
            .iter()
            .map(|n| JointControl {
                name: n.to_string(),
                tweaker: false,
            })
            .collect();
        for n in ["tweak_lips_0L", "tweak_lips_0R"] {
            controls.push(JointControl {
                name: n.into(),
                tweaker: true,
            });
        }
        SynthJointOptions {
            seed,
            controls,
            n_joints: 40,
            n_combinations: 10,
            target_nnz: 1200,
            with_mesh: true,
            n_vertices: 150,
        }
    }
    /// The MetaHuman-scale rig of Section 5.1: 174 controls (97 primary + 77 tweakers) →
    /// 814 PSD controls (640 combinations) → 870 joints × 9 = 7,830 DOFs, ≈745,284 nonzeros;
    /// set `with_mesh` for a skinned face of ICT size (26,719 vertices).
    pub fn metahuman_scale() -> Self {
        SynthJointOptions {
            seed: 2026,
            controls: METAHUMAN_CONTROLS
                .iter()
                .enumerate()
                .map(|(i, n)| JointControl {
                    name: n.to_string(),
                    tweaker: i >= METAHUMAN_N_PRIMARY,
                })
                .collect(),
            n_joints: 870,
            n_combinations: 640,
            target_nnz: 745_284,
            with_mesh: false,
            n_vertices: 26_719,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Side {
    L,
    R,
    C,
}

/// (centre x, centre y, spread x, spread y, joint pairs, centre joints) per face region, in
/// the order brow, eye, nose, cheek, lips, jaw, misc — 409 pairs + 52 centre = 870 joints.
const REGIONS: [(f64, f64, f64, f64, usize, usize); 7] = [
    (0.30, 0.45, 0.20, 0.06, 55, 10),
    (0.30, 0.25, 0.15, 0.07, 80, 0),
    (0.07, 0.02, 0.07, 0.15, 20, 14),
    (0.42, -0.05, 0.15, 0.15, 90, 0),
    (0.12, -0.38, 0.14, 0.07, 96, 8),
    (0.30, -0.70, 0.30, 0.15, 60, 16),
    (0.20, -0.90, 0.20, 0.10, 8, 4),
];
const LIPS: usize = 4;
/// Sign of each DOF under the mirror x → −x (tx, ry, rz flip).
const MIRROR_SIGN: [f64; 9] = [-1.0, 1.0, 1.0, 1.0, -1.0, -1.0, 1.0, 1.0, 1.0];
/// DOFs of a centre joint that a symmetric column may move.
const SYMMETRIC_DOFS: [usize; 6] = [1, 2, 3, 6, 7, 8];
/// Typical magnitude of each DOF (translation, radians, log-scale).
const DOF_AMP: [f64; 9] = [0.01, 0.01, 0.01, 0.08, 0.08, 0.08, 0.03, 0.03, 0.03];

/// Depth of the synthetic face surface at (x, y).
fn face_z(x: f64, y: f64) -> f64 {
    0.55 * (1.0 - (x / 0.85).powi(2) - (y / 1.15).powi(2))
        .max(0.0)
        .sqrt()
        + 0.12 * (-(x * x / 0.004 + y * y / 0.03)).exp()
}

fn region_of(name: &str) -> usize {
    let base = name.strip_prefix("tweak_").unwrap_or(name);
    for (prefix, r) in [
        ("brow", 0),
        ("eye", 1),
        ("nose", 2),
        ("cheek", 3),
        ("mouth", 4),
        ("lips", 4),
        ("jaw", 5),
        ("chin", 5),
    ] {
        if base.starts_with(prefix) {
            return r;
        }
    }
    6
}

/// Side and mirror partner name of a control.
fn side_of(name: &str) -> (Side, Option<String>, bool) {
    if name.contains("Left") {
        return (Side::L, Some(name.replace("Left", "Right")), true);
    }
    if name.contains("Right") {
        return (Side::R, Some(name.replace("Right", "Left")), true);
    }
    if let Some(stem) = name.strip_suffix('L') {
        return (Side::L, Some(format!("{stem}R")), false);
    }
    if let Some(stem) = name.strip_suffix('R') {
        return (Side::R, Some(format!("{stem}L")), false);
    }
    (Side::C, None, false)
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum ColKind {
    /// Left side and centre joints; mirrored for the right partner.
    Left,
    /// Every joint; mirrored for the partner (jawLeft/jawRight).
    Full,
    /// Mirror-symmetric by construction.
    Symmetric,
}

struct Layout {
    pos: Vec<[f64; 3]>,
    side: Vec<Side>,
    mirror: Vec<usize>,
}

fn make_joints(n_joints: usize, rng: &mut ChaCha8Rng) -> Layout {
    let scale = n_joints as f64 / 870.0;
    let mut pos = Vec::new();
    let mut side = Vec::new();
    let mut mirror = Vec::new();
    for (r, &(cx, cy, sx, sy, pairs, centre)) in REGIONS.iter().enumerate() {
        let pairs = ((pairs as f64 * scale).round() as usize).max(1);
        let centre = (centre as f64 * scale).round() as usize;
        for _ in 0..pairs {
            let (x, y) = if r == LIPS {
                let phi: f64 = rng.gen_range(-1.5..1.5);
                let rad: f64 = rng.gen_range(0.7..1.1);
                (
                    0.25 * rad * phi.cos() + 0.01,
                    -0.38 + 0.09 * rad * phi.sin(),
                )
            } else {
                (
                    (cx + sx * rng.gen_range(-1.0..1.0)).max(0.02),
                    cy + sy * rng.gen_range(-1.0..1.0),
                )
            };
            let z = face_z(x, y) - 0.02;
            let k = pos.len();
            pos.push([x, y, z]);
            pos.push([-x, y, z]);
            side.push(Side::L);
            side.push(Side::R);
            mirror.push(k + 1);
            mirror.push(k);
        }
        for _ in 0..centre {
            let y = cy + sy * rng.gen_range(-1.0..1.0);
            let k = pos.len();
            pos.push([0.0, y, face_z(0.0, y) - 0.03]);
            side.push(Side::C);
            mirror.push(k);
        }
    }
    Layout { pos, side, mirror }
}

/// One canonical column: (joint, dof, value) entries.
fn gen_column(
    rng: &mut ChaCha8Rng,
    lay: &Layout,
    kind: ColKind,
    anchor: [f64; 2],
    budget: usize,
) -> Vec<(usize, usize, f64)> {
    let mut cand: Vec<(f64, usize)> = (0..lay.pos.len())
        .filter(|&k| kind == ColKind::Full || lay.side[k] != Side::R)
        .map(|k| {
            let d = (lay.pos[k][0] - anchor[0]).powi(2) + (lay.pos[k][1] - anchor[1]).powi(2);
            (d, k)
        })
        .collect();
    cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut out = Vec::new();
    let mut left = budget;
    for (d2, k) in cand {
        if left == 0 {
            break;
        }
        let falloff = 0.3 + 0.7 * (-d2 / 0.05).exp();
        let val = |a: usize, rng: &mut ChaCha8Rng| {
            let v: f64 = rng.gen_range(-1.0..1.0);
            DOF_AMP[a] * falloff * if v.abs() < 0.05 { 0.05 } else { v }
        };
        match (kind, lay.side[k]) {
            (ColKind::Symmetric, Side::C) => {
                for &a in SYMMETRIC_DOFS.iter().take(left) {
                    out.push((k, a, val(a, rng)));
                    left -= 1;
                }
            }
            (ColKind::Symmetric, _) => {
                let take = (left / 2).min(9);
                if take == 0 {
                    break;
                }
                for a in 0..take {
                    let v = val(a, rng);
                    out.push((k, a, v));
                    out.push((lay.mirror[k], a, v * MIRROR_SIGN[a]));
                    left -= 2;
                }
            }
            _ => {
                for a in 0..left.min(9) {
                    out.push((k, a, val(a, rng)));
                }
                left -= left.min(9);
            }
        }
    }
    out
}

fn mirror_column(lay: &Layout, col: &[(usize, usize, f64)]) -> Vec<(usize, usize, f64)> {
    col.iter()
        .map(|&(k, a, v)| (lay.mirror[k], a, v * MIRROR_SIGN[a]))
        .collect()
}

/// A synthetic joint rig of plausible structure (Section 5.1): joints local to face regions
/// (brows, eyes, nose, cheeks, a lips ring, jaw), each PSD column moving the joints nearest to
/// its control's region, mirror-symmetric left/right (joint positions and column values),
/// deterministic from the seed. See [`SynthJointOptions::small`] and
/// [`SynthJointOptions::metahuman_scale`]. The rig outputs DOFs; with a mesh, switch with
/// [`JointRig::set_output`].
pub fn synth_joint_rig(opts: SynthJointOptions) -> Result<JointRig> {
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let lay = make_joints(opts.n_joints, &mut rng);
    let names: Vec<&str> = opts.controls.iter().map(|c| c.name.as_str()).collect();
    let info = control_info(&names);
    let anchors = place_anchors(&names, &info, &mut rng);
    let pool = combination_pool(&opts.controls, &names, &info, &mut rng);
    let (combos, combo_pair) = pick_combinations(pool, &info, opts.n_combinations);
    let weight = budgets(&opts.controls, &info, &combo_pair, &mut rng);
    let unit = opts.target_nnz as f64 / weight.iter().sum::<f64>().max(1e-300);
    let cols = gen_columns(
        &mut rng,
        &lay,
        &info,
        &anchors,
        (&combos, &combo_pair),
        &weight,
        unit,
    );
    let matrix = pack_columns(&cols);
    let mut rig = JointRig::new(opts.controls.clone(), combos, lay.pos.clone(), matrix)?;
    if opts.with_mesh {
        let (rest, faces) = face_mesh(opts.n_vertices);
        let influences = skin_weights(&rest, &lay.pos);
        rig.set_skin(
            rest,
            influences,
            Some(Topology {
                faces,
                ..Default::default()
            }),
        )?;
    }
    Ok(rig)
}

/// Per control: side, partner index, full span.
type ControlInfo = (Side, Option<usize>, bool);

fn control_info(names: &[&str]) -> Vec<ControlInfo> {
    names
        .iter()
        .map(|nm| {
            let (s, partner, full) = side_of(nm);
            let p = partner.and_then(|p| names.iter().position(|x| *x == p));
            match p {
                Some(p) => (s, Some(p), full),
                None => (Side::C, None, full),
            }
        })
        .collect()
}

/// The anchor of each control in its region (a right control mirrors its left partner).
fn place_anchors(names: &[&str], info: &[ControlInfo], rng: &mut ChaCha8Rng) -> Vec<[f64; 2]> {
    let n = names.len();
    let mut anchors = vec![[0.0, 0.0]; n];
    for j in 0..n {
        let (s, partner, full) = info[j];
        if s == Side::R {
            continue;
        }
        let (cx, cy, sx, sy, _, _) = REGIONS[region_of(names[j])];
        let y = cy + 0.5 * sy * rng.gen_range(-1.0..1.0);
        let x = if s == Side::C || full {
            0.0
        } else {
            (cx + 0.5 * sx * rng.gen_range(-1.0..1.0)).max(0.03)
        };
        anchors[j] = [x, y];
        if let Some(p) = partner {
            anchors[p] = [-x, y];
        }
    }
    anchors
}

fn mirror_ctrl(info: &[ControlInfo], j: usize) -> usize {
    info[j].1.unwrap_or(j)
}

/// Candidate combinations: canonical (left or centre) sets, each added with its mirror;
/// same-region triples of left primaries, and tweaker × primary pairs; shuffled.
fn combination_pool(
    controls: &[JointControl],
    names: &[&str],
    info: &[ControlInfo],
    rng: &mut ChaCha8Rng,
) -> Vec<Vec<usize>> {
    let n = controls.len();
    let primary: Vec<usize> = (0..n).filter(|&j| !controls[j].tweaker).collect();
    let mut pool: Vec<Vec<usize>> = Vec::new();
    for (x, &a) in primary.iter().enumerate() {
        for &b in &primary[x + 1..] {
            let (ra, rb) = (region_of(names[a]), region_of(names[b]));
            let (sa, sb) = (info[a].0, info[b].0);
            let near = ra == rb || (ra.min(rb) == 4 && ra.max(rb) == 5);
            if !near || sa == Side::R || sb == Side::R {
                if near
                    && ((sa == Side::L && mirror_ctrl(info, a) == b)
                        || (sb == Side::L && mirror_ctrl(info, b) == a))
                {
                    pool.push(vec![a, b]);
                }
                continue;
            }
            pool.push(vec![a, b]);
        }
    }
    // Same-region triples of left primaries, and tweaker × primary pairs.
    let lefts: Vec<usize> = primary
        .iter()
        .copied()
        .filter(|&j| info[j].0 == Side::L)
        .collect();
    for (x, &a) in lefts.iter().enumerate() {
        for (y, &b) in lefts.iter().enumerate().skip(x + 1) {
            for &c in &lefts[y + 1..] {
                let r = region_of(names[a]);
                if region_of(names[b]) == r && region_of(names[c]) == r && rng.gen_bool(0.1) {
                    pool.push(vec![a, b, c]);
                }
            }
        }
    }
    for j in 0..n {
        if controls[j].tweaker && info[j].0 != Side::R {
            for &a in &primary {
                if region_of(names[a]) == region_of(names[j]) && info[a].0 == info[j].0 {
                    pool.push(vec![a, j]);
                }
            }
        }
    }
    // Deterministic shuffle.
    for i in (1..pool.len()).rev() {
        let k = rng.gen_range(0..=i);
        pool.swap(i, k);
    }
    pool
}

/// The first `n_combinations` distinct sets of the pool, each with its mirror; per combo the
/// index of its mirror combo when added second.
fn pick_combinations(
    pool: Vec<Vec<usize>>,
    info: &[ControlInfo],
    n_combinations: usize,
) -> (Vec<Vec<usize>>, Vec<Option<usize>>) {
    let mut combos: Vec<Vec<usize>> = Vec::new();
    let mut combo_pair: Vec<Option<usize>> = Vec::new(); // index of the mirror combo (if added second)
    for set in pool {
        if combos.len() >= n_combinations {
            break;
        }
        let mut s = set.clone();
        s.sort_unstable();
        let mut m: Vec<usize> = s.iter().map(|&j| mirror_ctrl(info, j)).collect();
        m.sort_unstable();
        if combos.contains(&s) || combos.contains(&m) {
            continue;
        }
        if m == s {
            combos.push(s);
            combo_pair.push(None);
        } else if combos.len() + 2 <= n_combinations {
            combos.push(s);
            combo_pair.push(None);
            let first = combos.len() - 1;
            combos.push(m);
            combo_pair.push(Some(first));
        }
    }
    (combos, combo_pair)
}

/// Budgets: weight 1.6 primary, 0.5 tweaker, 1.0 combination, × a shared random factor.
fn budgets(
    controls: &[JointControl],
    info: &[ControlInfo],
    combo_pair: &[Option<usize>],
    rng: &mut ChaCha8Rng,
) -> Vec<f64> {
    let n = controls.len();
    let n_psd = n + combo_pair.len();
    let mut weight = vec![0.0; n_psd];
    for j in 0..n {
        if info[j].0 == Side::R {
            continue;
        }
        let f = rng.gen_range(0.6..1.4) * if controls[j].tweaker { 0.5 } else { 1.6 };
        weight[j] = f;
        if let Some(p) = info[j].1 {
            weight[p] = f;
        }
    }
    for k in 0..combo_pair.len() {
        weight[n + k] = match combo_pair[k] {
            Some(first) => weight[n + first],
            None => rng.gen_range(0.6..1.4),
        };
    }
    weight
}

/// The kind of a PSD column of a control set.
fn col_kind(info: &[ControlInfo], set: &[usize]) -> ColKind {
    let mut m: Vec<usize> = set.iter().map(|&j| mirror_ctrl(info, j)).collect();
    m.sort_unstable();
    if m == set {
        ColKind::Symmetric
    } else if set.iter().any(|&j| info[j].2) {
        ColKind::Full
    } else {
        ColKind::Left
    }
}

/// The PSD columns: controls first, then combinations; a right control or a mirror combo
/// copies its partner's column mirrored.
fn gen_columns(
    rng: &mut ChaCha8Rng,
    lay: &Layout,
    info: &[ControlInfo],
    anchors: &[[f64; 2]],
    (combos, combo_pair): (&[Vec<usize>], &[Option<usize>]),
    weight: &[f64],
    unit: f64,
) -> Vec<Vec<(usize, usize, f64)>> {
    let n = info.len();
    let mut cols: Vec<Vec<(usize, usize, f64)>> = vec![Vec::new(); n + combos.len()];
    for j in 0..n {
        if info[j].0 == Side::R {
            continue;
        }
        let kind = col_kind(info, &[j]);
        let budget = (weight[j] * unit).round() as usize;
        let col = gen_column(rng, lay, kind, anchors[j], budget);
        if let Some(p) = info[j].1 {
            cols[p] = mirror_column(lay, &col);
        }
        cols[j] = col;
    }
    for k in 0..combos.len() {
        if combo_pair[k].is_some() {
            continue;
        }
        let set = &combos[k];
        let kind = col_kind(info, set);
        let mut anchor = [0.0, 0.0];
        for &j in set {
            anchor[0] += anchors[j][0] / set.len() as f64;
            anchor[1] += anchors[j][1] / set.len() as f64;
        }
        if kind == ColKind::Symmetric {
            anchor[0] = anchor[0].abs();
        }
        let budget = (weight[n + k] * unit).round() as usize;
        let col = gen_column(rng, lay, kind, anchor, budget);
        if let Some(m) = (0..combos.len()).find(|&x| combo_pair[x] == Some(k)) {
            cols[n + m] = mirror_column(lay, &col);
        }
        cols[n + k] = col;
    }
    cols
}

/// The columns as a sparse matrix (rows sorted, duplicates dropped).
fn pack_columns(cols: &[Vec<(usize, usize, f64)>]) -> JointMatrix {
    let mut matrix = JointMatrix {
        col_ptr: vec![0],
        ..Default::default()
    };
    for col in cols {
        let mut rows: Vec<(u32, f64)> = col
            .iter()
            .map(|&(k, a, v)| ((DOFS_PER_JOINT * k + a) as u32, v))
            .collect();
        rows.sort_by_key(|r| r.0);
        rows.dedup_by_key(|r| r.0);
        for (r, v) in rows {
            matrix.row_idx.push(r);
            matrix.values.push(v);
        }
        matrix.col_ptr.push(matrix.row_idx.len());
    }
    matrix
}

/// A face-like open surface of exactly `nv` vertices (a grid on the depth field `face_z`),
/// quads where all four corners exist.
fn face_mesh(nv: usize) -> (Vec<f64>, Vec<Vec<u32>>) {
    let cols = ((nv as f64 * 1.5 / 1.7).sqrt().round() as usize).max(2);
    let rows = nv.div_ceil(cols).max(2);
    let mut rest = Vec::with_capacity(3 * nv);
    for v in 0..nv {
        let (r, c) = (v / cols, v % cols);
        let x = -0.75 + 1.5 * c as f64 / (cols - 1) as f64;
        let y = 0.65 - 1.7 * r as f64 / (rows - 1) as f64;
        rest.extend_from_slice(&[x, y, face_z(x, y)]);
    }
    let mut faces = Vec::new();
    for r in 0..rows - 1 {
        for c in 0..cols - 1 {
            let q = [
                r * cols + c,
                r * cols + c + 1,
                (r + 1) * cols + c + 1,
                (r + 1) * cols + c,
            ];
            if q.iter().all(|&i| i < nv) {
                faces.push(q.iter().map(|&i| i as u32).collect());
            }
        }
    }
    (rest, faces)
}

/// Four nearest joints per vertex, weights ∝ 1/(d² + ε), normalised.
fn skin_weights(rest: &[f64], joints: &[[f64; 3]]) -> Vec<Vec<(u32, f64)>> {
    rest.par_chunks(3)
        .map(|x| {
            let mut best: Vec<(f64, usize)> = Vec::with_capacity(5);
            for (k, p) in joints.iter().enumerate() {
                let d = (x[0] - p[0]).powi(2) + (x[1] - p[1]).powi(2) + (x[2] - p[2]).powi(2);
                if best.len() < 4 || d < best[best.len() - 1].0 {
                    let at = best.partition_point(|b| b.0 <= d);
                    best.insert(at, (d, k));
                    best.truncate(4);
                }
            }
            let w: Vec<f64> = best.iter().map(|b| 1.0 / (b.0 + 1e-3)).collect();
            let s: f64 = w.iter().sum();
            best.iter()
                .zip(&w)
                .map(|(b, wi)| (b.1 as u32, wi / s))
                .collect()
        })
        .collect()
}
