//! Simon-Says expression sets (Section 4): named expressions with their controls, masks and
//! weights, shipped built in (`arkit`, `arkit-full`, `metahuman-semantic`, `game-character`)
//! and user-definable as TOML; named face regions derived automatically from the rig.
//!
//! TOML layout:
//! ```toml
//! name = "my-set"
//! optional = false                  # optional: the default of every expression's `optional`
//! [[expression]]
//! name = "jaw_open"                 # snake_case, unique
//! controls = ["jawOpen"]            # each at 1 — or a table: { jawOpen = 0.25, mouthClose = 0.5 }
//! mask = "jaw"                      # optional: a region, "auto" (default), or a .txt/.npy index file
//! weight = 1.0                      # optional (default 1)
//! keep = ["mouthClose"]             # optional: interfering controls `--augment` must leave at 0
//! optional = true                   # optional: left out on a rig that lacks one of its controls
//!                                   # (default false: an error naming the control)
//! ```

use crate::error::{Error, Result};
use crate::rig::{Rig, RigExt};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The built-in sets: (name, TOML text).
pub const BUILTIN: [(&str, &str); 4] = [
    ("arkit", include_str!("builtin/arkit.toml")),
    ("arkit-full", include_str!("builtin/arkit-full.toml")),
    (
        "metahuman-semantic",
        include_str!("builtin/metahuman-semantic.toml"),
    ),
    (
        "game-character",
        include_str!("builtin/game-character.toml"),
    ),
];

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SetFile {
    name: Option<String>,
    /// The default of every expression's `optional` (default false).
    #[serde(default)]
    optional: bool,
    #[serde(default)]
    expression: Vec<ExprFile>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum ControlsFile {
    List(Vec<String>),
    Table(BTreeMap<String, f64>),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ExprFile {
    name: String,
    controls: ControlsFile,
    mask: Option<String>,
    weight: Option<f64>,
    #[serde(default)]
    keep: Vec<String>,
    optional: Option<bool>,
}

/// Where an expression's mask comes from.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub enum MaskSpec {
    /// The regions of the expression's own controls (the default).
    Auto,
    /// A named region.
    Region(String),
    /// A file of vertex indices (.txt: whitespace/comma separated; .npy: integers).
    File(PathBuf),
}

/// One expression as written.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Expression {
    /// snake_case name (also the capture's file stem).
    pub name: String,
    /// (control name, value).
    pub controls: Vec<(String, f64)>,
    /// Its mask.
    pub mask: MaskSpec,
    /// Weight in Eq. 33.
    pub weight: f64,
    /// Interfering controls that augmentation (Eq. 32) must leave at zero.
    pub keep: Vec<String>,
    /// Left out (not an error) on a rig that lacks one of its controls.
    pub optional: bool,
    /// 1-based line of the expression's `name =` in its file (for messages).
    pub line: usize,
}

/// An expression set.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ExpressionSet {
    /// Set name.
    pub name: String,
    /// Expressions, in order.
    pub expressions: Vec<Expression>,
    /// The file it came from ("<built-in NAME>" for built-ins).
    pub source: PathBuf,
    #[serde(skip)]
    text: String,
}

fn is_snake_case(s: &str) -> bool {
    !s.is_empty()
        && s.chars().next().is_some_and(|c| c.is_ascii_lowercase())
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
}

impl ExpressionSet {
    /// The files the set reads besides itself (its expressions' mask files), for a command's
    /// output plan: no output may overwrite them.
    pub fn files(&self) -> Vec<PathBuf> {
        self.expressions
            .iter()
            .filter_map(|e| match &e.mask {
                MaskSpec::File(p) => Some(p.clone()),
                _ => None,
            })
            .collect()
    }

    /// A built-in set by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Self> {
        if let Some((_, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Self::parse(text, Path::new(&format!("<built-in {name_or_path}>")));
        }
        let p = Path::new(name_or_path);
        if p.extension().is_some_and(|e| e == "toml") || p.exists() {
            let text = crate::files::read_to_string(p)?;
            return Self::parse(&text, p);
        }
        Err(Error::invalid(format!(
            "unknown expression set `{name_or_path}`: not a built-in ({}) and no such file",
            BUILTIN.iter().map(|b| b.0).collect::<Vec<_>>().join(", ")
        )))
    }

    /// Parses a set from TOML text; `path` names it in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let file: SetFile = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|s| text[..s.start].lines().count().max(1));
            Error::parse(path, line, e.message().to_string())
        })?;
        let mut expressions = Vec::new();
        let mut seen = std::collections::HashSet::new();
        // Lines are counted forward from the previous expression's name (linear in the text).
        let (mut search_from, mut counted_to, mut line) = (0usize, 0usize, 1usize);
        for ef in file.expression {
            // Line of this expression's name, for messages.
            let needle = format!("\"{}\"", ef.name);
            let pos = text[search_from..]
                .find(&needle)
                .map(|p| p + search_from)
                .unwrap_or(search_from);
            search_from = pos + 1;
            line += text[counted_to..pos].matches('\n').count();
            counted_to = pos;
            if !is_snake_case(&ef.name) {
                return Err(Error::parse(
                    path,
                    Some(line),
                    format!("expression name `{}` must be snake_case", ef.name),
                ));
            }
            if !seen.insert(ef.name.clone()) {
                return Err(Error::parse(
                    path,
                    Some(line),
                    format!("duplicate expression name `{}`", ef.name),
                ));
            }
            let controls = match ef.controls {
                ControlsFile::List(l) => l.into_iter().map(|c| (c, 1.0)).collect::<Vec<_>>(),
                ControlsFile::Table(t) => t.into_iter().collect(),
            };
            if let Some((_, (c, _))) = controls
                .iter()
                .enumerate()
                .find(|(k, (c, _))| controls[..*k].iter().any(|(d, _)| d == c))
            {
                return Err(Error::parse(
                    path,
                    Some(line),
                    format!(
                        "expression `{}` lists the control `{c}` twice; expected each control once",
                        ef.name
                    ),
                ));
            }
            if let Some((c, v)) = controls.iter().find(|(_, v)| !v.is_finite()) {
                return Err(Error::parse(
                    path,
                    Some(line),
                    format!("value of `{c}` is not finite: {v}"),
                ));
            }
            let weight = ef.weight.unwrap_or(1.0);
            if !(weight.is_finite() && weight >= 0.0) {
                return Err(Error::parse(
                    path,
                    Some(line),
                    format!("weight must be a finite number ≥ 0, got {weight}"),
                ));
            }
            let mask = match ef.mask.as_deref() {
                None | Some("auto") => MaskSpec::Auto,
                Some(m) if m.ends_with(".txt") || m.ends_with(".npy") || m.contains('/') => {
                    // A file the set names is read only from inside the set's own folder.
                    let base = match path.parent() {
                        Some(p) if !p.as_os_str().is_empty() => p,
                        _ => Path::new("."),
                    };
                    let field = format!("expression `{}`: mask", ef.name);
                    // An absolute path is taken as the relative one it names inside the folder.
                    let rel = Path::new(m)
                        .canonicalize()
                        .ok()
                        .filter(|_| Path::new(m).is_absolute())
                        .and_then(|c| {
                            let b = base.canonicalize().ok()?;
                            c.strip_prefix(&b)
                                .ok()
                                .map(|r| r.to_string_lossy().into_owned())
                        });
                    let m = rel.as_deref().unwrap_or(m);
                    MaskSpec::File(crate::files::resolve_within(path, &field, base, m).map_err(
                        |e| match e {
                            Error::Parse { message, .. } => Error::parse(path, Some(line), message),
                            other => other,
                        },
                    )?)
                }
                Some(m) => MaskSpec::Region(m.to_string()),
            };
            expressions.push(Expression {
                name: ef.name,
                controls,
                mask,
                weight,
                keep: ef.keep,
                optional: ef.optional.unwrap_or(file.optional),
                line,
            });
        }
        if expressions.is_empty() {
            return Err(Error::parse(path, None, "the set has no [[expression]]"));
        }
        Ok(ExpressionSet {
            name: file.name.unwrap_or_else(|| path.display().to_string()),
            expressions,
            source: path.to_path_buf(),
            text: text.to_string(),
        })
    }

    /// The TOML text of the set (written next to synthetic captures, for instance).
    pub fn text(&self) -> &str {
        &self.text
    }

    /// Resolves names against a rig: control indices, masks as point indices.
    pub fn resolve(&self, rig: &dyn Rig) -> Result<ResolvedSet> {
        let regions = Regions::derive(rig);
        let n = rig.n_controls();
        let mut out = Vec::new();
        let mut skipped = Vec::new();
        let mut any_known = false;
        'expressions: for e in &self.expressions {
            let mut c = vec![0.0; n];
            let mut known = false;
            for (name, v) in &e.controls {
                // Exact name, else the rig's spelling of the same ARKit shape (crate::arkit).
                let found = crate::arkit::resolve(name, rig.control_names());
                if found.is_empty() && e.optional {
                    tracing::info!(
                        "expression `{}` left out: the rig has no control `{name}`",
                        e.name
                    );
                    skipped.push(e.name.clone());
                    continue 'expressions;
                }
                if found.is_empty() {
                    let line = self.line_of(name, e.line);
                    return Err(Error::parse(
                        &self.source,
                        Some(line),
                        format!(
                            "expression `{}`: the rig has no control `{name}`{}",
                            e.name,
                            suggest(name, rig.control_names())
                        ),
                    ));
                }
                for i in found {
                    let (lo, hi) = rig.bounds()[i];
                    if !(lo..=hi).contains(v) {
                        return Err(Error::parse(
                            &self.source,
                            Some(self.line_of(name, e.line)),
                            format!(
                                "expression `{}`: strength {v} of control `{name}` is outside its bounds [{lo}, {hi}]",
                                e.name
                            ),
                        ));
                    }
                    c[i] = *v;
                    known = true;
                }
            }
            // Only an expression that is kept counts (an optional one may be left out above).
            any_known |= known;
            let mut keep = vec![false; n];
            for name in &e.keep {
                let found = crate::arkit::resolve(name, rig.control_names());
                if found.is_empty() {
                    return Err(Error::parse(
                        &self.source,
                        Some(self.line_of(name, e.line)),
                        format!(
                            "expression `{}`: `keep` names unknown control `{name}`",
                            e.name
                        ),
                    ));
                }
                for i in found {
                    keep[i] = true;
                }
            }
            let mask = match &e.mask {
                MaskSpec::Auto => {
                    if e.controls.is_empty() {
                        None
                    } else {
                        Some(regions.of_controls(rig, &c))
                    }
                }
                MaskSpec::Region(r) => {
                    Some(regions.get(r).map(|v| v.to_vec()).ok_or_else(|| {
                        Error::parse(
                            &self.source,
                            Some(e.line),
                            format!(
                                "expression `{}`: unknown region `{r}` (known: {})",
                                e.name,
                                regions.names().join(", ")
                            ),
                        )
                    })?)
                }
                MaskSpec::File(p) => Some(read_index_file(p, rig.n_points())?),
            };
            out.push(ResolvedExpression {
                name: e.name.clone(),
                controls: c,
                mask,
                weight: e.weight,
                keep_zero: keep,
            });
        }
        let has_nonzero = out.iter().any(|e| e.controls.iter().any(|v| *v != 0.0));
        if !any_known || !has_nonzero {
            return Err(Error::invalid(format!(
                "expression set `{}` ({}) activates no control of this rig",
                self.name,
                self.source.display()
            )));
        }
        Ok(ResolvedSet {
            name: self.name.clone(),
            expressions: out,
            skipped,
            regions,
        })
    }

    fn line_of(&self, needle: &str, from_line: usize) -> usize {
        let lines: Vec<&str> = self.text.lines().collect();
        (from_line.saturating_sub(1)..lines.len())
            .find(|&i| lines[i].contains(needle))
            .map_or(from_line, |i| i + 1)
    }
}

fn suggest(name: &str, known: &[String]) -> String {
    let low = name.to_lowercase().replace('_', "");
    known
        .iter()
        .find(|k| k.to_lowercase().replace('_', "") == low)
        .map(|k| format!(" (did you mean `{k}`?)"))
        .unwrap_or_default()
}

/// Reads a vertex-index file (.txt or .npy) and checks the indices against the rig.
pub fn read_index_file(path: &Path, n_points: usize) -> Result<Vec<u32>> {
    let text = crate::files::read(path)?;
    let mut idx = Vec::new();
    if path.extension().is_some_and(|e| e == "npy") {
        let arr = npyz::NpyFile::new(&text[..])
            .map_err(|e| Error::parse(path, None, format!("not a .npy file: {e}")))?;
        let values: Vec<i64> = arr.into_vec::<i64>().map_err(|e| {
            Error::parse(
                path,
                None,
                format!("expected an integer array of vertex indices: {e}"),
            )
        })?;
        for v in values {
            if v < 0 || v as usize >= n_points {
                return Err(Error::parse(
                    path,
                    None,
                    format!("vertex index {v} is out of range 0..{n_points}"),
                ));
            }
            idx.push(v as u32);
        }
    } else {
        let s = String::from_utf8_lossy(&text);
        for (ln, line) in s.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("");
            for tok in line
                .split(|c: char| c.is_whitespace() || c == ',')
                .filter(|t| !t.is_empty())
            {
                let v: i64 = tok.parse().map_err(|_| {
                    Error::parse(path, Some(ln + 1), format!("`{tok}` is not a vertex index"))
                })?;
                if v < 0 || v as usize >= n_points {
                    return Err(Error::parse(
                        path,
                        Some(ln + 1),
                        format!("vertex index {v} is out of range 0..{n_points}"),
                    ));
                }
                idx.push(v as u32);
            }
        }
    }
    idx.sort_unstable();
    idx.dedup();
    if idx.is_empty() {
        return Err(Error::parse(
            path,
            None,
            "holds no vertex index; expected the indices of the points the expression's error counts on",
        ));
    }
    Ok(idx)
}

/// An expression resolved against a rig.
#[derive(Clone, Debug)]
pub struct ResolvedExpression {
    /// Name.
    pub name: String,
    /// c_k (length n).
    pub controls: Vec<f64>,
    /// Point indices whose error counts (None = all).
    pub mask: Option<Vec<u32>>,
    /// Weight.
    pub weight: f64,
    /// Controls augmentation must leave at zero.
    pub keep_zero: Vec<bool>,
}

impl ResolvedExpression {
    /// The primary controls: those the expression asks for (H(|c|) of Eq. 32).
    pub fn primary(&self) -> Vec<bool> {
        self.controls.iter().map(|v| *v != 0.0).collect()
    }
}

/// A resolved set.
#[derive(Clone, Debug)]
pub struct ResolvedSet {
    /// Set name.
    pub name: String,
    /// Expressions.
    pub expressions: Vec<ResolvedExpression>,
    /// The optional expressions left out, since the rig lacks one of their controls.
    pub skipped: Vec<String>,
    /// The rig's regions.
    pub regions: Regions,
}

/// Named face regions derived from which points each control moves.
#[derive(Clone, Debug, Default)]
pub struct Regions {
    regions: BTreeMap<String, Vec<u32>>,
    /// Per control, the points it moves.
    pub moved: Vec<Vec<u32>>,
}

/// The region of a control, from its name (ARKit and MetaHuman conventions).
pub fn region_of_control(name: &str) -> &'static str {
    let l = name.to_lowercase();
    if l.starts_with("brow") {
        "brows"
    } else if l.starts_with("eye") || l.starts_with("pupil") {
        "eyes"
    } else if l.starts_with("nose") {
        "nose"
    } else if l.starts_with("cheek") {
        "cheeks"
    } else if l.starts_with("jaw") {
        "jaw"
    } else if l.starts_with("mouth") || l.starts_with("lip") || l.starts_with("tongue") {
        "mouth"
    } else {
        "other"
    }
}

impl Regions {
    /// Derives regions: a control moves a point when its displacement at full activation
    /// exceeds 2% of the control's largest displacement; a region is the union over its
    /// controls. Also `upper_face`, `lower_face` and `face`.
    pub fn derive(rig: &dyn Rig) -> Regions {
        let n = rig.n_controls();
        let theta = rig.params();
        let zero = vec![0.0; n];
        let rest = rig.eval(&zero, theta);
        let np = rig.n_points();
        let dim = (rig.n_outputs() / np).max(1);
        let mut moved = Vec::with_capacity(n);
        for j in 0..n {
            let mut c = zero.clone();
            let (lo, hi) = rig.bounds()[j];
            c[j] = if hi.is_finite() && hi != 0.0 {
                hi
            } else if lo.is_finite() && lo != 0.0 {
                lo
            } else {
                1.0
            };
            let v = rig.eval(&c, theta);
            let disp: Vec<f64> = (0..np)
                .map(|p| {
                    (0..dim)
                        .map(|d| (v[p * dim + d] - rest[p * dim + d]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect();
            let mx = disp.iter().cloned().fold(0.0, f64::max);
            moved.push(
                (0..np as u32)
                    .filter(|&p| mx > 0.0 && disp[p as usize] > 0.02 * mx)
                    .collect::<Vec<u32>>(),
            );
        }
        let mut regions: BTreeMap<String, Vec<u32>> = BTreeMap::new();
        for (j, name) in rig.control_names().iter().enumerate() {
            regions
                .entry(region_of_control(name).to_string())
                .or_default()
                .extend(&moved[j]);
        }
        let union = |names: &[&str], r: &BTreeMap<String, Vec<u32>>| -> Vec<u32> {
            names
                .iter()
                .filter_map(|n| r.get(*n))
                .flatten()
                .cloned()
                .collect()
        };
        let upper = union(&["brows", "eyes", "nose"], &regions);
        let lower = union(&["cheeks", "mouth", "jaw"], &regions);
        let face: Vec<u32> = regions.values().flatten().cloned().collect();
        regions.insert("upper_face".into(), upper);
        regions.insert("lower_face".into(), lower);
        regions.insert("face".into(), face);
        for v in regions.values_mut() {
            v.sort_unstable();
            v.dedup();
        }
        Regions { regions, moved }
    }
    /// A region's points.
    pub fn get(&self, name: &str) -> Option<&[u32]> {
        self.regions.get(name).map(|v| v.as_slice())
    }
    /// Region names.
    pub fn names(&self) -> Vec<String> {
        self.regions.keys().cloned().collect()
    }
    /// The auto mask of an expression: the union of the regions of its active controls.
    pub fn of_controls(&self, rig: &dyn Rig, c: &[f64]) -> Vec<u32> {
        // A point mask rather than sorting the concatenated regions: linear in the points
        // (the sort dominated resolving a set; `cargo fuzz run expressions` timed out on it).
        let mut hit = vec![false; rig.n_points()];
        for (j, v) in c.iter().enumerate() {
            if *v != 0.0 {
                if let Some(r) = self.get(region_of_control(&rig.control_names()[j])) {
                    for &p in r {
                        if p as usize >= hit.len() {
                            hit.resize(p as usize + 1, false);
                        }
                        hit[p as usize] = true;
                    }
                }
            }
        }
        (0..hit.len() as u32).filter(|&p| hit[p as usize]).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A control listed twice in one expression and an empty mask file are errors, and so is
    /// a mask outside the set's folder.
    #[test]
    fn doubtful_expressions_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("s.toml");
        let set = |body: &str| format!("name = \"s\"\n\n[[expression]]\nname = \"jaw\"\n{body}\n");
        let e = ExpressionSet::parse(&set("controls = [\"jawOpen\", \"jawOpen\"]"), &p)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("s.toml:4") && e.contains("`jawOpen` twice"),
            "{e}"
        );
        std::fs::write(d.path().join("empty.txt"), "# nothing\n").unwrap();
        let s = ExpressionSet::parse(&set("controls = [\"jawOpen\"]\nmask = \"empty.txt\""), &p)
            .unwrap();
        let MaskSpec::File(m) = &s.expressions[0].mask else {
            panic!("a file mask")
        };
        let e = read_index_file(m, 10).unwrap_err().to_string();
        assert!(
            e.contains("empty.txt") && e.contains("no vertex index"),
            "{e}"
        );
        let e = ExpressionSet::parse(&set("controls = [\"jawOpen\"]\nmask = \"/etc/m.txt\""), &p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("s.toml:4") && e.contains("is absolute"), "{e}");
    }

    #[test]
    fn builtins_parse_with_expected_sizes() {
        let a = ExpressionSet::load("arkit").unwrap();
        assert_eq!(a.expressions.len(), 22);
        let b = a
            .expressions
            .iter()
            .find(|e| e.name == "b_pop_phoneme")
            .unwrap();
        assert_eq!(b.controls.len(), 7);
        let m = ExpressionSet::load("metahuman-semantic").unwrap();
        assert_eq!(m.expressions.len(), 22);
        let g = ExpressionSet::load("game-character").unwrap();
        assert_eq!(g.expressions.len(), 15);
        // Every ARKit shape but tongueOut and mouthClose alone, one side at a time.
        let f = ExpressionSet::load("arkit-full").unwrap();
        assert_eq!(f.expressions.len(), 50);
        let asked: std::collections::BTreeSet<&str> = f
            .expressions
            .iter()
            .flat_map(|e| e.controls.iter().map(|(n, _)| n.as_str()))
            .collect();
        assert_eq!(asked.len(), 51, "{asked:?}");
        assert!(f
            .expressions
            .iter()
            .filter(|e| e.controls.len() == 1)
            .all(|e| e.controls[0].1 == 1.0));
    }

    /// Parsing is linear in the set's size (32k expressions parsed in 22.7 s when every name
    /// was checked against all earlier ones and every line number counted from the start);
    /// line numbers stay exact.
    #[test]
    fn large_sets_parse_in_linear_time_with_line_numbers() {
        let n = 40_000;
        let mut text: String = (0..n)
            .map(|i| format!("[[expression]]\nname = \"e{i}\"\ncontrols = {{ jawOpen = 0.5 }}\n\n"))
            .collect();
        let t0 = std::time::Instant::now();
        let set = ExpressionSet::parse(&text, Path::new("big.toml")).unwrap();
        assert_eq!(set.expressions.len(), n);
        assert_eq!(set.expressions[n - 1].line, 4 * (n - 1) + 2);
        text.push_str("[[expression]]\nname = \"e7\"\ncontrols = []\n");
        let e = ExpressionSet::parse(&text, Path::new("big.toml")).unwrap_err();
        assert!(
            e.to_string().contains(&format!("big.toml:{}", 4 * n + 2)),
            "{e}"
        );
        assert!(
            e.to_string().contains("duplicate expression name `e7`"),
            "{e}"
        );
        let secs = t0.elapsed().as_secs_f64();
        assert!(secs < 10.0, "{secs} s");
    }

    #[test]
    fn bad_sets_are_clear_errors() {
        let p = Path::new("set.toml");
        let e = ExpressionSet::parse("[[expression]]\nname = \"a\"\ncontrols = []\n[[expression]]\nname = \"a\"\ncontrols = []\n", p).unwrap_err();
        assert!(
            e.to_string().contains("set.toml:5") && e.to_string().contains("duplicate"),
            "{e}"
        );
        let e = ExpressionSet::parse("[[expression]]\nname = \"JawOpen\"\ncontrols = []\n", p)
            .unwrap_err();
        assert!(e.to_string().contains("snake_case"), "{e}");
        let e =
            ExpressionSet::parse("[[expression]]\nname = \"a\"\ncontrols = 3\n", p).unwrap_err();
        assert!(e.to_string().contains("set.toml:"), "{e}");
        let e = ExpressionSet::load("no-such-set").unwrap_err();
        assert!(e.to_string().contains("arkit"), "{e}");
    }

    /// An optional expression naming a control the rig lacks is left out and listed; without
    /// `optional` it is an error naming the control and the line.
    #[test]
    fn optional_expressions_are_left_out_on_rigs_without_their_controls() {
        let rig = crate::rig::demo::demo_rig();
        let text = "optional = true\n[[expression]]\nname = \"neutral\"\ncontrols = []\n[[expression]]\nname = \"jaw_open\"\ncontrols = [\"jawOpen\"]\n[[expression]]\nname = \"mouth_left\"\ncontrols = [\"mouthLeft\"]\n";
        let set = ExpressionSet::parse(text, Path::new("set.toml")).unwrap();
        let r = set.resolve(&rig).unwrap();
        let names: Vec<&str> = r.expressions.iter().map(|e| e.name.as_str()).collect();
        assert_eq!(names, ["neutral", "jaw_open"]);
        assert_eq!(r.skipped, ["mouth_left"]);
        let strict = text.replacen("optional = true\n", "", 1);
        let e = ExpressionSet::parse(&strict, Path::new("set.toml"))
            .unwrap()
            .resolve(&rig)
            .unwrap_err();
        assert!(
            e.to_string().contains("set.toml:9") && e.to_string().contains("`mouthLeft`"),
            "{e}"
        );
        // The demo rig (41 shapes: no gazes, no mouthLeft/Right, no mouthShrug) keeps the
        // rest of `arkit-full`.
        let full = ExpressionSet::load("arkit-full")
            .unwrap()
            .resolve(&rig)
            .unwrap();
        assert_eq!(full.expressions.len(), 42);
        assert_eq!(full.skipped.len(), 8, "{:?}", full.skipped);
    }
}
