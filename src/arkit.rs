//! ARKit-52 blendshape names in all their spellings: one alias table.
//!
//! The 52 shapes of Apple's ARKit face tracking are spelled three ways by the rigs facecal
//! meets:
//! - Apple's own names: `browDownLeft`, `eyeBlinkRight`, `browInnerUp`, `cheekPuff`, …;
//! - the `_L` / `_R` spellings (three.js's `facecap.glb`, many DCC exports): `browDown_L`,
//!   `eyeBlink_R`, `browInnerUp`, …;
//! - ICT-FaceKit's, which also split two of the unsided shapes into halves: `browInnerUp` ↔
//!   `browInnerUp_L` + `browInnerUp_R`, `cheekPuff` ↔ `cheekPuff_L` + `cheekPuff_R`.
//!
//! A name's [`Key`] is its ARKit shape and side, whatever the spelling (case-insensitive).
//! [`resolve`] finds the rig controls a name stands for: the exact name first, else the
//! control with the same key, else the whole shape for a half (`browInnerUp_L` →
//! `browInnerUp`), else both halves for a whole (`browInnerUp` → `_L` and `_R`). Names that
//! are not ARKit shapes (Ready Player Me's `viseme_aa`, VRoid's `Fcl_EYE_Close_L`) have no key
//! and only ever match exactly.

/// Which side of the face a shape moves.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Side {
    /// `…Left`, `…_L`.
    Left,
    /// `…Right`, `…_R`.
    Right,
}

/// An ARKit shape and side: `base` is Apple's spelling without the side (`browDown`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Key {
    /// Apple's name of the shape without its side.
    pub base: &'static str,
    /// The side; `None` for an unsided shape (or a shape named whole).
    pub side: Option<Side>,
}

/// The 18 ARKit shapes that come in a left and a right version (36 names).
pub const SIDED: [&str; 18] = [
    "browDown",
    "browOuterUp",
    "cheekSquint",
    "eyeBlink",
    "eyeLookDown",
    "eyeLookIn",
    "eyeLookOut",
    "eyeLookUp",
    "eyeSquint",
    "eyeWide",
    "mouthDimple",
    "mouthFrown",
    "mouthLowerDown",
    "mouthPress",
    "mouthSmile",
    "mouthStretch",
    "mouthUpperUp",
    "noseSneer",
];

/// The 16 unsided ARKit shapes.
pub const UNSIDED: [&str; 16] = [
    "browInnerUp",
    "cheekPuff",
    "jawForward",
    "jawLeft",
    "jawOpen",
    "jawRight",
    "mouthClose",
    "mouthFunnel",
    "mouthLeft",
    "mouthPucker",
    "mouthRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "tongueOut",
];

const SUFFIXES: [(&str, Side); 12] = [
    ("_Left", Side::Left),
    ("_Right", Side::Right),
    ("_left", Side::Left),
    ("_right", Side::Right),
    ("Left", Side::Left),
    ("Right", Side::Right),
    ("_L", Side::Left),
    ("_R", Side::Right),
    ("_l", Side::Left),
    ("_r", Side::Right),
    (".L", Side::Left),
    (".R", Side::Right),
];

fn find(list: &[&'static str], name: &str) -> Option<&'static str> {
    list.iter().copied().find(|b| b.eq_ignore_ascii_case(name))
}

/// The ARKit shape and side of a control name in any of the spellings, or `None` for a name
/// that is not an ARKit shape.
pub fn key(name: &str) -> Option<Key> {
    if let Some(base) = find(&UNSIDED, name) {
        return Some(Key { base, side: None });
    }
    for (suf, side) in SUFFIXES {
        if let Some(stem) = name.strip_suffix(suf) {
            if let Some(base) = find(&SIDED, stem).or_else(|| find(&UNSIDED, stem)) {
                return Some(Key {
                    base,
                    side: Some(side),
                });
            }
        }
    }
    None
}

/// Apple's spelling of a key (`browDownLeft`; a half of an unsided shape as `browInnerUp_L`).
pub fn apple_name(k: Key) -> String {
    match (k.side, SIDED.contains(&k.base)) {
        (None, _) => k.base.to_string(),
        (Some(Side::Left), true) => format!("{}Left", k.base),
        (Some(Side::Right), true) => format!("{}Right", k.base),
        (Some(Side::Left), false) => format!("{}_L", k.base),
        (Some(Side::Right), false) => format!("{}_R", k.base),
    }
}

/// The controls of `controls` that `name` stands for (indices, in control order): the exact
/// name; else the control with the same ARKit key; else, for a half of an unsided shape, the
/// whole shape; else, for a whole shape, its two halves. Empty when none fits.
pub fn resolve(name: &str, controls: &[String]) -> Vec<usize> {
    if let Some(i) = controls.iter().position(|c| c == name) {
        return vec![i];
    }
    let Some(k) = key(name) else {
        return Vec::new();
    };
    let keys: Vec<Option<Key>> = controls.iter().map(|c| key(c)).collect();
    let with = |want: Key| keys.iter().position(|&x| x == Some(want));
    if let Some(i) = with(k) {
        return vec![i];
    }
    match k.side {
        Some(_) => with(Key {
            base: k.base,
            side: None,
        })
        .into_iter()
        .collect(),
        None => {
            let l = with(Key {
                base: k.base,
                side: Some(Side::Left),
            });
            let r = with(Key {
                base: k.base,
                side: Some(Side::Right),
            });
            match (l, r) {
                (Some(l), Some(r)) => vec![l.min(r), l.max(r)],
                _ => Vec::new(),
            }
        }
    }
}

/// The automatic map of source names onto target controls through the alias table: per
/// source name, the target controls it drives and with what weight. A source name that is a
/// target control keeps it (weight 1); a whole shape drives both halves (weight 1 each); when
/// several source names land on one target control (two halves onto the whole) they are
/// averaged. Names without a match get an empty route.
pub fn auto_map(source: &[String], target: &[String]) -> Vec<Vec<(usize, f64)>> {
    let routes: Vec<Vec<usize>> = source.iter().map(|s| resolve(s, target)).collect();
    let mut count = vec![0usize; target.len()];
    for r in &routes {
        for &j in r {
            count[j] += 1;
        }
    }
    routes
        .into_iter()
        .map(|r| r.into_iter().map(|j| (j, 1.0 / count[j] as f64)).collect())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn the_table_has_the_52_shapes() {
        assert_eq!(2 * SIDED.len() + UNSIDED.len(), 52);
        for b in SIDED {
            for s in [Side::Left, Side::Right] {
                let k = Key {
                    base: b,
                    side: Some(s),
                };
                assert_eq!(key(&apple_name(k)), Some(k));
            }
        }
    }

    #[test]
    fn spellings_share_a_key() {
        let k = key("browDownLeft").unwrap();
        for n in ["browDown_L", "BrowDownLeft", "browDown.L", "browdown_l"] {
            assert_eq!(key(n), Some(k), "{n}");
        }
        assert_eq!(key("jawLeft").unwrap().side, None);
        assert_eq!(key("mouthLeft").unwrap().base, "mouthLeft");
        assert_eq!(
            key("eyeLookInRight"),
            Some(Key {
                base: "eyeLookIn",
                side: Some(Side::Right)
            })
        );
        for n in [
            "viseme_aa",
            "Fcl_EYE_Close_L",
            "Fcl_MTH_A",
            "mouthOpen",
            "PupilDilate_L",
        ] {
            assert_eq!(key(n), None, "{n}");
        }
    }

    #[test]
    fn resolve_handles_splits_both_ways() {
        let apple = names(&["browInnerUp", "eyeBlinkLeft", "cheekPuff", "viseme_aa"]);
        assert_eq!(resolve("browInnerUp_L", &apple), [0]);
        assert_eq!(resolve("eyeBlink_L", &apple), [1]);
        assert_eq!(resolve("eyeBlink_R", &apple), Vec::<usize>::new());
        assert_eq!(resolve("viseme_aa", &apple), [3]);
        let ict = names(&["browInnerUp_R", "browInnerUp_L", "eyeBlink_L"]);
        assert_eq!(resolve("browInnerUp", &ict), [0, 1]);
        assert_eq!(resolve("eyeBlinkLeft", &ict), [2]);
        // Two halves onto one whole shape are averaged; a whole onto two halves drives both.
        let m = auto_map(
            &names(&["browInnerUp_L", "browInnerUp_R", "eyeBlink_L"]),
            &apple,
        );
        assert_eq!(m, vec![vec![(0, 0.5)], vec![(0, 0.5)], vec![(1, 1.0)]]);
        let m = auto_map(&names(&["browInnerUp"]), &ict);
        assert_eq!(m, vec![vec![(0, 1.0), (1, 1.0)]]);
    }
}
