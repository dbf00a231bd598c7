//! Simon-Says captures by a performer: noise, head motion and the mistakes real performers
//! make.
//!
//! A performer asked for an expression sometimes does something else as well or instead
//! ([`MistakeKind`]): a stray control of the same region (a left cheek squint with some of
//! the right), the other side of a one-sided expression, the intended expression overdone or
//! underdone, a small stray anywhere on the face, or (the classic generator's only kind) a
//! control of another region.

use super::Profile;
use crate::expressions::{region_of_control, ResolvedSet};
use crate::rig::{Rig, RigExt};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// What a performer gets wrong in one capture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MistakeKind {
    /// A control of another face region than every asked-for one, at 0.3-0.5 (classic).
    OtherRegion,
    /// A control of the same region as an asked-for one, at 0.15-0.4.
    SameRegion,
    /// The other side of a one-sided expression, at 0.2-0.5 (a same-region stray where the
    /// expression has no free other side).
    OtherSide,
    /// The whole expression 1.1-1.3 times as strong as asked.
    Overdone,
    /// The whole expression 0.7-0.9 times as strong as asked.
    Underdone,
    /// Any control not asked for, anywhere on the face, at 0.1-0.3: close to what noise and
    /// identity mismatch explain.
    Stray,
}

impl MistakeKind {
    /// Every kind a real performer makes (the `hard` profile).
    pub const REAL: [MistakeKind; 5] = [
        MistakeKind::SameRegion,
        MistakeKind::OtherSide,
        MistakeKind::Overdone,
        MistakeKind::Underdone,
        MistakeKind::Stray,
    ];
}

/// Which mistakes a performer makes.
#[derive(Clone, Debug, Serialize)]
pub struct MistakeOptions {
    /// The share of the expressions (all but the neutral) performed with a mistake (hard 0.25).
    pub rate: f64,
    /// A fixed number of mistaken expressions instead of `rate` (classic: 3).
    pub count: Option<usize>,
    /// The kinds, drawn uniformly (hard: [`MistakeKind::REAL`]; classic: other region).
    pub kinds: Vec<MistakeKind>,
}

impl MistakeOptions {
    /// A profile's mistakes.
    pub fn of_profile(profile: Profile) -> Self {
        match profile {
            Profile::Hard => MistakeOptions {
                rate: 0.25,
                count: None,
                kinds: MistakeKind::REAL.to_vec(),
            },
            Profile::Classic => MistakeOptions {
                rate: 0.0,
                count: Some(3),
                kinds: vec![MistakeKind::OtherRegion],
            },
        }
    }
    /// No mistakes.
    pub fn none() -> Self {
        MistakeOptions {
            rate: 0.0,
            count: Some(0),
            kinds: Vec::new(),
        }
    }
    /// Whether any mistake is made.
    pub fn any(&self) -> bool {
        !self.kinds.is_empty() && self.count.map_or(self.rate > 0.0, |c| c > 0)
    }
}

/// A mistake injected into a capture.
#[derive(Clone, Debug, Serialize)]
pub struct Mistake {
    /// Expression name.
    pub expression: String,
    /// What went wrong.
    pub kind: MistakeKind,
    /// The control added (strays), or the first asked-for control (over- and underdone).
    pub control: String,
    /// The added control's value, or the factor of the expression (over- and underdone).
    pub value: f64,
}

impl Mistake {
    /// Whether the mistake adds a control (a stray of some kind) rather than scaling the
    /// expression.
    pub fn adds_control(&self) -> bool {
        !matches!(self.kind, MistakeKind::Overdone | MistakeKind::Underdone)
    }
}

/// The left/right partner of a control among `names`.
fn partner_of(names: &[String], j: usize) -> Option<usize> {
    let (_, other) = super::lr_partner(&names[j])?;
    names.iter().position(|n| *n == other)
}

/// Draws the mistake of expression `k` of kind `kind` (None when the expression leaves no
/// control for it).
fn draw_mistake(
    rig: &dyn Rig,
    set: &ResolvedSet,
    k: usize,
    kind: MistakeKind,
    rng: &mut ChaCha8Rng,
) -> Option<Mistake> {
    let names = rig.control_names();
    let e = &set.expressions[k];
    let asked: Vec<usize> = (0..names.len()).filter(|&j| e.controls[j] != 0.0).collect();
    let first = *asked.first()?;
    let regions: Vec<&str> = asked
        .iter()
        .map(|&j| region_of_control(&names[j]))
        .collect();
    let free = |j: usize| e.controls[j] == 0.0 && !set.regions.moved[j].is_empty();
    let pick = |cands: Vec<usize>, rng: &mut ChaCha8Rng| -> Option<usize> {
        (!cands.is_empty()).then(|| cands[rng.gen_range(0..cands.len())])
    };
    let same_region: Vec<usize> = (0..names.len())
        .filter(|&j| free(j) && regions.contains(&region_of_control(&names[j])))
        .collect();
    let stray = |control: usize, lo: f64, hi: f64, kind, rng: &mut ChaCha8Rng| Mistake {
        expression: e.name.clone(),
        kind,
        control: names[control].clone(),
        value: rng.gen_range(lo..hi),
    };
    match kind {
        MistakeKind::OtherRegion => {
            let others = (0..names.len())
                .filter(|&j| free(j) && !regions.contains(&region_of_control(&names[j])))
                .collect();
            pick(others, rng).map(|j| stray(j, 0.3, 0.5, kind, rng))
        }
        MistakeKind::SameRegion => pick(same_region, rng).map(|j| stray(j, 0.15, 0.4, kind, rng)),
        MistakeKind::OtherSide => {
            let sides: Vec<usize> = asked
                .iter()
                .filter_map(|&j| partner_of(names, j))
                .filter(|&p| free(p))
                .collect();
            match pick(sides, rng) {
                Some(j) => Some(stray(j, 0.2, 0.5, kind, rng)),
                None => pick(same_region, rng)
                    .map(|j| stray(j, 0.15, 0.4, MistakeKind::SameRegion, rng)),
            }
        }
        MistakeKind::Overdone | MistakeKind::Underdone => {
            let (lo, hi) = if kind == MistakeKind::Overdone {
                (1.1, 1.3)
            } else {
                (0.7, 0.9)
            };
            Some(Mistake {
                expression: e.name.clone(),
                kind,
                control: names[first].clone(),
                value: rng.gen_range(lo..hi),
            })
        }
        MistakeKind::Stray => {
            let any = (0..names.len()).filter(|&j| free(j)).collect();
            pick(any, rng).map(|j| stray(j, 0.1, 0.3, kind, rng))
        }
    }
}

/// The mistakes of a performer on `set` (at most one per expression).
pub(super) fn draw_mistakes(
    rig: &dyn Rig,
    set: &ResolvedSet,
    o: &MistakeOptions,
    rng: &mut ChaCha8Rng,
) -> Vec<Mistake> {
    let candidates: Vec<usize> = set
        .expressions
        .iter()
        .enumerate()
        .filter(|(_, e)| e.controls.iter().any(|v| *v != 0.0))
        .map(|(k, _)| k)
        .collect();
    if !o.any() || candidates.is_empty() {
        return Vec::new();
    }
    let mut mistakes = Vec::new();
    match o.count {
        // The classic choice: every seventh candidate from the fourth.
        Some(count) => {
            let mut chosen: Vec<usize> = Vec::new();
            for t in 0..count.min(candidates.len()) {
                let k = candidates[(t * 7 + 3) % candidates.len()];
                if chosen.contains(&k) {
                    continue;
                }
                let kind = o.kinds[t % o.kinds.len()];
                if let Some(m) = draw_mistake(rig, set, k, kind, rng) {
                    chosen.push(k);
                    mistakes.push(m);
                }
            }
        }
        None => {
            let count = (o.rate.clamp(0.0, 1.0) * candidates.len() as f64).round() as usize;
            let mut order = candidates.clone();
            for t in 0..count {
                let s = rng.gen_range(t..order.len());
                order.swap(t, s);
            }
            let mut chosen = order[..count].to_vec();
            chosen.sort_unstable();
            for k in chosen {
                let kind = o.kinds[rng.gen_range(0..o.kinds.len())];
                // A kind the expression leaves no control for becomes a stray anywhere.
                if let Some(m) = draw_mistake(rig, set, k, kind, rng)
                    .or_else(|| draw_mistake(rig, set, k, MistakeKind::Stray, rng))
                {
                    mistakes.push(m);
                }
            }
        }
    }
    mistakes
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expressions::ExpressionSet;
    use crate::rig::RigExt;
    use crate::synth::{captures, Performer, SynthOptions};
    use rand::SeedableRng;

    fn set(rig: &dyn Rig, name: &str) -> ResolvedSet {
        ExpressionSet::load(name).unwrap().resolve(rig).unwrap()
    }

    /// The default profile: mistakes in a quarter of the captures, of every kind over a few
    /// performers, each of the kind it says (a stray of the asked-for region, the asked-for
    /// control's other side, a scale in its range).
    #[test]
    fn the_hard_profile_makes_every_kind_of_mistake_in_a_quarter_of_the_captures() {
        let rig = crate::rig::demo::demo_rig();
        let s = set(&rig, "arkit-full");
        let names = rig.control_names();
        let moving = s
            .expressions
            .iter()
            .filter(|e| e.controls.iter().any(|c| *c != 0.0))
            .count();
        let mut kinds = std::collections::BTreeSet::new();
        for seed in 1..=5 {
            let o = SynthOptions {
                seed,
                ..SynthOptions::default()
            };
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let ms = draw_mistakes(&rig, &s, &o.mistakes, &mut rng);
            assert_eq!(ms.len(), (0.25 * moving as f64).round() as usize);
            for m in &ms {
                kinds.insert(format!("{:?}", m.kind));
                let e = s
                    .expressions
                    .iter()
                    .find(|e| e.name == m.expression)
                    .unwrap();
                let j = rig.control_index(&m.control).unwrap();
                let asked: Vec<&str> = (0..names.len())
                    .filter(|&i| e.controls[i] != 0.0)
                    .map(|i| names[i].as_str())
                    .collect();
                match m.kind {
                    MistakeKind::Overdone => assert!((1.1..1.3).contains(&m.value), "{m:?}"),
                    MistakeKind::Underdone => assert!((0.7..0.9).contains(&m.value), "{m:?}"),
                    _ => {
                        assert_eq!(e.controls[j], 0.0, "{m:?}: a stray must not be asked for");
                        assert!((0.1..0.5).contains(&m.value), "{m:?}");
                    }
                }
                match m.kind {
                    MistakeKind::SameRegion => assert!(
                        asked
                            .iter()
                            .any(|a| region_of_control(a) == region_of_control(&m.control)),
                        "{m:?} vs {asked:?}"
                    ),
                    MistakeKind::OtherSide => assert!(
                        asked.iter().any(|a| {
                            let i = rig.control_index(a).unwrap();
                            partner_of(names, i) == Some(j)
                        }),
                        "{m:?} vs {asked:?}"
                    ),
                    MistakeKind::Overdone | MistakeKind::Underdone => {
                        assert!(asked.contains(&m.control.as_str()), "{m:?}")
                    }
                    _ => {}
                }
            }
        }
        for k in MistakeKind::REAL {
            assert!(kinds.contains(&format!("{k:?}")), "no {k:?} in {kinds:?}");
        }
    }

    /// The classic profile keeps the earlier generator's three mistakes of another region.
    #[test]
    fn the_classic_profile_makes_three_other_region_mistakes() {
        let rig = crate::rig::demo::demo_rig();
        let s = set(&rig, "arkit");
        let o = SynthOptions::of_profile(Profile::Classic);
        let p = Performer::new(&rig, None, &o).unwrap();
        let (_, ms) = captures(&rig, &p, &s, &o);
        assert_eq!(ms.len(), 3);
        for m in &ms {
            assert_eq!(m.kind, MistakeKind::OtherRegion);
            let e = s
                .expressions
                .iter()
                .find(|e| e.name == m.expression)
                .unwrap();
            let regions: Vec<&str> = (0..e.controls.len())
                .filter(|&i| e.controls[i] != 0.0)
                .map(|i| region_of_control(&rig.control_names()[i]))
                .collect();
            assert!(!regions.contains(&region_of_control(&m.control)), "{m:?}");
            assert!((0.3..0.5).contains(&m.value));
        }
    }

    /// An over- or underdone expression is the asked-for one scaled about the neutral: with no
    /// noise and no head motion, its capture less the neutral is the factor times the
    /// performer's own.
    #[test]
    fn an_overdone_capture_is_the_expression_scaled_about_the_neutral() {
        let rig = crate::rig::demo::demo_rig();
        let s = set(&rig, "arkit");
        let mut o = SynthOptions {
            noise: 0.0,
            head_rotation_deg: 0.0,
            head_translation: 0.0,
            ..SynthOptions::default()
        };
        o.mistakes = MistakeOptions {
            rate: 1.0,
            count: None,
            kinds: vec![MistakeKind::Overdone, MistakeKind::Underdone],
        };
        let p = Performer::new(&rig, None, &o).unwrap();
        let (caps, ms) = captures(&rig, &p, &s, &o);
        let neutral = p.geometry(&rig, &vec![0.0; rig.n_controls()]);
        assert!(!ms.is_empty());
        for m in &ms {
            let k = s
                .expressions
                .iter()
                .position(|e| e.name == m.expression)
                .unwrap();
            let clean = p.geometry(&rig, &s.expressions[k].controls);
            for ((c, v), n) in caps[k].iter().zip(&clean).zip(&neutral) {
                assert!((c - n - m.value * (v - n)).abs() < 1e-9);
            }
        }
    }
}
