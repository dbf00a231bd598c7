//! Synthetic performers for experiments and tests: a hidden "true" face that a rig of the
//! framework cannot reproduce exactly ([`performer`]), its Simon-Says captures with the
//! mistakes real performers make ([`mistakes`]) and performances with ground-truth controls
//! ([`takes`]); the performer's true and oracle rigs; the default expression sets of a rig.
//!
//! Synthetic rigs and models live here too: [`joint`] (the MetaHuman-scale joint rig of
//! Section 5.1) and [`flame`] (a FLAME-structured model and semantic map, Section 6.3).

use crate::error::{Error, Result};
use crate::expressions::region_of_control;
use crate::linalg;
use crate::rig::{Rig, RigExt};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub mod captures;
pub mod flame;
pub mod joint;
pub mod mistakes;
pub mod performer;
pub mod takes;
pub mod view;

pub use captures::captures;
pub use flame::{synth_flame, synth_semantic_map};
pub use joint::{synth_joint_rig, SynthJointOptions, METAHUMAN_CONTROLS, METAHUMAN_N_PRIMARY};
pub use mistakes::{Mistake, MistakeKind, MistakeOptions};
pub use performer::{Performer, SynthOptions};
pub use takes::{perform, range_of_motion, single_controls, speech};

/// Which generator's defaults a [`SynthOptions`] starts from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Profile {
    /// What real performers do (the default): see the module docs.
    #[default]
    Hard,
    /// The earlier generator: mixing within regions, mild responses, three other-region
    /// mistakes.
    Classic,
}

impl Profile {
    /// The profile of a name (`hard`, `classic`).
    pub fn parse(s: &str) -> Result<Profile> {
        match s {
            "hard" => Ok(Profile::Hard),
            "classic" => Ok(Profile::Classic),
            other => Err(Error::invalid(format!(
                "unknown performer profile `{other}`: expected `hard` or `classic`"
            ))),
        }
    }
    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Hard => "hard",
            Profile::Classic => "classic",
        }
    }
}

/// The largest extent of a point set (flat xyz).
pub(crate) fn face_size(rest: &[f64]) -> f64 {
    linalg::extent3(rest)
        .into_iter()
        .fold(0.0, f64::max)
        .max(1e-9)
}

/// A standard normal draw (Box-Muller).
pub(crate) fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
    let u2: f64 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// The rig the performer would be if it were exactly of the rig's framework: the same rig with
/// θ = θ* and the neutral = rest + identity offset (RigExt::set_params / RigExt::set_rest). Mixing,
/// response curves and correctives are not representable and stay hidden.
pub fn true_rig(rig: &mut dyn Rig, p: &Performer) -> Result<()> {
    rig.set_params(&p.theta);
    let mut rest = rig.rest(&p.theta);
    linalg::axpy(1.0, &p.identity, &mut rest);
    rig.set_rest(&rest)
}

/// The best a linear rig can do for this performer: a blendshape rig on the performer's true
/// neutral v*(0) whose shape j is the performer's own geometry change for control j alone,
/// v*(e_j) − v*(0) — its same-region mixing and its scale included, its response curves and
/// correctives not (a linear rig cannot hold them). No calibration from expressions that move
/// several controls at once can do better than this in general: they show only the sum of
/// their controls' shapes. The template's bounds and topology are kept. Vertex rigs only.
pub fn oracle_rig(rig: &dyn Rig, p: &Performer) -> Result<crate::rig::BlendshapeRig> {
    use crate::rig::blendshape::{BlendshapeRig, Shape};
    let n = rig.n_controls();
    if rig.output_kind() != crate::rig::OutputKind::Vertices {
        return Err(Error::invalid(format!(
            "the oracle rig needs vertex outputs; this {} rig has none",
            rig.framework()
        )));
    }
    let zero = vec![0.0; n];
    let base = p.geometry(rig, &zero);
    let shapes: Vec<Shape> = (0..n)
        .into_par_iter()
        .map(|j| {
            let mut e = zero.clone();
            e[j] = 1.0;
            let d = linalg::sub(&p.geometry(rig, &e), &base);
            // Points the control does not move keep exactly their value: a sparse shape.
            Shape::from_dense(rig.control_names()[j].clone(), &d, Some(0.0))
        })
        .collect();
    let mut out = BlendshapeRig::new(base, shapes)?;
    out.set_bounds(rig.bounds().to_vec())?;
    out.set_topology(rig.topology().cloned());
    Ok(out)
}

/// The default expression set for a rig: the first of [`default_expression_sets`].
pub fn default_expression_set(rig: &dyn Rig) -> Result<crate::expressions::ExpressionSet> {
    let mut sets = default_expression_sets(rig)?;
    Ok(sets.swap_remove(0))
}

/// The expression sets a rig can make, the default first: of `arkit-full`, `arkit` and
/// `metahuman-semantic` (in this order) those whose every control the rig has, then one built
/// from the rig's own controls ([`expressions_from_controls`]) where it can be built. Never
/// empty.
///
/// `arkit-full` comes first: a rig with every ARKit shape (ICT-FaceKit, a full ARKit glTF) is
/// calibrated from one capture per shape and side, since from `arkit`'s left+right and
/// four-brow expressions calibration sees only the sum of those shapes, and never sees the
/// shapes `arkit` does not ask for (README, "One capture per shape"). A rig that lacks some
/// of them (the demo rig) gets `arkit`.
pub fn default_expression_sets(rig: &dyn Rig) -> Result<Vec<crate::expressions::ExpressionSet>> {
    use crate::expressions::ExpressionSet;
    let mut out = Vec::new();
    for name in ["arkit-full", "arkit", "metahuman-semantic"] {
        let set = ExpressionSet::load(name)?;
        let all = set
            .expressions
            .iter()
            .flat_map(|e| e.controls.iter())
            .all(|(c, _)| !crate::arkit::resolve(c, rig.control_names()).is_empty());
        if all {
            out.push(set);
        }
    }
    // The set built from the rig's controls is only needed where no built-in one fits.
    match expressions_from_controls(rig) {
        Ok(set) => out.push(set),
        Err(e) if out.is_empty() => return Err(e),
        Err(_) => {}
    }
    Ok(out)
}

/// The left/right partner of a control name (`_L`/`_R`, `Left`/`Right`, `_l`/`_r`), if any.
pub(crate) fn lr_partner(name: &str) -> Option<(String, String)> {
    const PAIRS: [(&str, &str); 6] = [
        ("_L", "_R"),
        ("_l", "_r"),
        ("Left", "Right"),
        ("left", "right"),
        (".L", ".R"),
        ("L", "R"),
    ];
    for (l, r) in PAIRS {
        if let Some(stem) = name.strip_suffix(l) {
            return Some((stem.to_string(), format!("{stem}{r}")));
        }
    }
    None
}

fn snake(name: &str) -> String {
    let mut out = String::new();
    let mut prev_lower = false;
    for ch in name.chars() {
        if ch.is_ascii_alphanumeric() {
            if ch.is_ascii_uppercase() && prev_lower {
                out.push('_');
            }
            prev_lower = ch.is_ascii_lowercase() || ch.is_ascii_digit();
            out.push(ch.to_ascii_lowercase());
        } else {
            if !out.ends_with('_') {
                out.push('_');
            }
            prev_lower = false;
        }
    }
    let s = out.trim_matches('_').to_string();
    if s.starts_with(|c: char| c.is_ascii_lowercase()) {
        s
    } else {
        format!("c_{s}")
    }
}

/// An expression set built from the rig's controls (issue 7): a neutral, one expression per
/// left/right pair (both sides at 1) or per unpaired control, and a few combinations of two
/// expressions of different regions (at 0.6 each). Named `<rig framework>-controls`.
pub fn expressions_from_controls(rig: &dyn Rig) -> Result<crate::expressions::ExpressionSet> {
    use std::fmt::Write as _;
    let names = rig.control_names();
    let mut used = vec![false; names.len()];
    let mut groups: Vec<(String, Vec<String>)> = Vec::new();
    for (i, n) in names.iter().enumerate() {
        if used[i] {
            continue;
        }
        used[i] = true;
        let mut members = vec![n.clone()];
        let mut stem = n.clone();
        if let Some((s, partner)) = lr_partner(n) {
            if let Some(k) = names.iter().position(|m| *m == partner) {
                if !used[k] {
                    used[k] = true;
                    members.push(partner);
                    stem = s;
                }
            }
        }
        groups.push((stem, members));
    }
    let mut seen = std::collections::BTreeSet::new();
    let mut text = format!(
        "# Built from the controls of a {} rig: one expression per left/right pair or control,\n# plus a few combinations.\nname = \"{}-controls\"\n\n[[expression]]\nname = \"neutral\"\ncontrols = []\n",
        rig.framework(),
        rig.framework()
    );
    let quote = |s: &str| serde_json::to_string(s).unwrap_or_default();
    let mut exprs: Vec<(String, Vec<String>)> = Vec::new();
    for (stem, members) in &groups {
        let mut name = snake(stem);
        if name == "neutral" {
            name = "neutral_control".into();
        }
        let base = name.clone();
        let mut k = 2;
        while !seen.insert(name.clone()) {
            name = format!("{base}_{k}");
            k += 1;
        }
        exprs.push((name, members.clone()));
    }
    for (name, members) in &exprs {
        let list: Vec<String> = members.iter().map(|m| quote(m)).collect();
        let _ = write!(
            text,
            "\n[[expression]]\nname = \"{name}\"\ncontrols = [{}]\n",
            list.join(", ")
        );
    }
    // A few combinations: pairs of expressions from different regions.
    let mut combos = 0;
    'outer: for a in 0..exprs.len() {
        for b in a + 1..exprs.len() {
            if combos >= 3 {
                break 'outer;
            }
            let ra = region_of_control(&exprs[a].1[0]);
            let rb = region_of_control(&exprs[b].1[0]);
            if ra == rb || (a + b) % 3 != 0 {
                continue;
            }
            let mut name = format!("{}_and_{}", exprs[a].0, exprs[b].0);
            if !seen.insert(name.clone()) {
                name = format!("{name}_combo");
            }
            let list: Vec<String> = exprs[a]
                .1
                .iter()
                .chain(&exprs[b].1)
                .map(|m| format!("{} = 0.6", quote(m)))
                .collect();
            let _ = write!(
                text,
                "\n[[expression]]\nname = \"{name}\"\ncontrols = {{ {} }}\n",
                list.join(", ")
            );
            combos += 1;
        }
    }
    crate::expressions::ExpressionSet::parse(
        &text,
        std::path::Path::new(&format!(
            "<built from the {} rig's controls>",
            rig.framework()
        )),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::{BlendshapeRig, Shape};
    use rand::SeedableRng;

    /// The oracle holds each control's own geometry: with mixing, response curves and
    /// correctives switched off the performer is linear (its shapes mixed with others on
    /// their own points still are), and the oracle reproduces it for any controls; with the
    /// defaults, it still reproduces every single control at 1 (its own version of each shape
    /// included) and differs from the performer's θ* rig there.
    #[test]
    fn the_oracle_is_the_performers_linear_rig() {
        let demo = crate::rig::demo::demo_rig();
        let n = demo.n_controls();
        let linear = SynthOptions {
            seed: 3,
            mixing: 0.0,
            response: [1.0, 1.0],
            correctives: 0,
            ..Default::default()
        };
        let p = Performer::new(&demo, None, &linear).unwrap();
        let o = oracle_rig(&demo, &p).unwrap();
        assert_eq!(o.control_names(), demo.control_names());
        assert_eq!(o.bounds(), demo.bounds());
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..3 {
            let c: Vec<f64> = (0..n).map(|_| rng.gen_range(0.0..0.6)).collect();
            let d = linalg::norm_inf(&linalg::sub(
                &o.eval(&c, o.params()),
                &p.geometry(&demo, &c),
            ));
            assert!(d < 1e-9, "linear performer: oracle off by {d}");
        }
        let mixed = Performer::new(
            &demo,
            None,
            &SynthOptions {
                seed: 3,
                ..Default::default()
            },
        )
        .unwrap();
        let o = oracle_rig(&demo, &mixed).unwrap();
        let mut truth = demo.clone();
        true_rig(&mut truth, &mixed).unwrap();
        let (mut worst_oracle, mut worst_true) = (0.0f64, 0.0f64);
        for j in 0..n {
            let mut e = vec![0.0; n];
            e[j] = 1.0;
            let v = mixed.geometry(&demo, &e);
            worst_oracle =
                worst_oracle.max(linalg::norm_inf(&linalg::sub(&o.eval(&e, o.params()), &v)));
            worst_true = worst_true.max(linalg::norm_inf(&linalg::sub(
                &truth.eval(&e, truth.params()),
                &v,
            )));
        }
        assert!(
            worst_oracle < 1e-9,
            "oracle off by {worst_oracle} on a single control"
        );
        assert!(
            worst_true > 1e-3,
            "the θ* rig should miss the mixing ({worst_true})"
        );
    }

    #[test]
    fn default_sets() {
        let demo = crate::rig::demo::demo_rig();
        assert_eq!(default_expression_set(&demo).unwrap().name, "arkit");
        // A rig with every shape `arkit-full` names gets it (one capture per shape and side);
        // without one of them (here `mouthLeft`), the set of left+right expressions.
        let full = crate::expressions::ExpressionSet::load("arkit-full").unwrap();
        let mut every: Vec<String> = full
            .expressions
            .iter()
            .flat_map(|e| e.controls.iter().map(|c| c.0.clone()))
            .collect();
        every.sort();
        every.dedup();
        let rig_of = |names: &[String]| {
            let shapes = names
                .iter()
                .enumerate()
                .map(|(j, n)| {
                    let mut d = vec![0.0; 3 * names.len()];
                    d[3 * j] = 1.0;
                    Shape::from_dense(n.as_str(), &d, None)
                })
                .collect();
            BlendshapeRig::new(vec![0.0; 3 * names.len()], shapes).unwrap()
        };
        let set = default_expression_set(&rig_of(&every)).unwrap();
        assert_eq!(set.name, "arkit-full");
        assert_eq!(set.resolve(&rig_of(&every)).unwrap().expressions.len(), 50);
        let fewer: Vec<String> = every
            .iter()
            .filter(|n| *n != "mouthLeft")
            .cloned()
            .collect();
        assert_eq!(
            default_expression_set(&rig_of(&fewer)).unwrap().name,
            "arkit"
        );
        let names = [
            "JawOpen",
            "SmileLeft",
            "SmileRight",
            "eyeBlink_L",
            "eyeBlink_R",
            "tweakNose",
        ];
        let neutral: Vec<f64> = (0..12).map(|k| k as f64).collect();
        let shapes = names
            .iter()
            .enumerate()
            .map(|(j, n)| {
                let mut d = vec![0.0; 12];
                d[j % 12] = 1.0;
                Shape::from_dense(*n, &d, None)
            })
            .collect();
        let rig = BlendshapeRig::new(neutral, shapes).unwrap();
        let set = default_expression_set(&rig).unwrap();
        assert_eq!(set.name, "blendshape-controls");
        let e: Vec<(&str, Vec<&str>)> = set
            .expressions
            .iter()
            .map(|e| {
                (
                    e.name.as_str(),
                    e.controls.iter().map(|c| c.0.as_str()).collect(),
                )
            })
            .collect();
        assert_eq!(e[0], ("neutral", vec![]));
        assert_eq!(e[1], ("jaw_open", vec!["JawOpen"]));
        assert_eq!(e[2], ("smile", vec!["SmileLeft", "SmileRight"]));
        assert_eq!(e[3], ("eye_blink", vec!["eyeBlink_L", "eyeBlink_R"]));
        assert_eq!(e[4], ("tweak_nose", vec!["tweakNose"]));
        assert!(e.len() > 5, "combinations: {e:?}");
        set.resolve(&rig).unwrap();
        // The text round-trips (it is what `synth performer` writes).
        let again = crate::expressions::ExpressionSet::parse(set.text(), "x".as_ref()).unwrap();
        assert_eq!(again.expressions.len(), set.expressions.len());
    }
}
