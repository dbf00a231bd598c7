//! Retargeting: drive a target rig with controls tracked on a source rig, by name or through a
//! control map.
//!
//! Map file (TOML):
//! ```toml
//! source_framework = "blendshape"   # optional: checked against the target rig's framework
//! target_framework = "blendshape"   # optional: idem
//! [map]
//! jawOpen = "JawOpen"               # source control = target control
//! ```
//! A subset is fine: target controls nobody maps to stay at 0. Source controls not in the
//! map pass through by name when the target has them; otherwise they are an error. Several
//! source controls mapping to one target control add up. Values are clamped to the target's
//! bounds.

use crate::error::{Error, Result};
use crate::rig::{Rig, RigExt};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A source → target control map.
#[derive(Clone, Debug, Default)]
pub struct ControlMap {
    /// (source, target, 1-based line in the file).
    pub pairs: Vec<(String, String, usize)>,
    /// Framework the map was written for on the source side, if it says.
    pub source_framework: Option<String>,
    /// Framework the map was written for on the target side, if it says.
    pub target_framework: Option<String>,
    /// The file.
    pub path: PathBuf,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct MapFile {
    source_framework: Option<String>,
    target_framework: Option<String>,
    map: BTreeMap<String, String>,
}

impl ControlMap {
    /// Reads a map file (see the module docs).
    pub fn load(path: &Path) -> Result<ControlMap> {
        let text = crate::files::read_to_string(path)?;
        let f: MapFile = toml::from_str(&text).map_err(|e| {
            let line = e.span().map(|s| text[..s.start].lines().count().max(1));
            Error::parse(
                path,
                line,
                format!(
                    "{}; expected a table `[map]` of `source = \"target\"` entries",
                    e.message()
                ),
            )
        })?;
        let line_of = |key: &str| {
            text.lines()
                .position(|l| {
                    let l = l.trim_start().trim_start_matches('"');
                    l.starts_with(key)
                        && l[key.len()..]
                            .trim_start_matches('"')
                            .trim_start()
                            .starts_with('=')
                })
                .map_or(0, |i| i + 1)
        };
        for (field, fw) in [
            ("source_framework", &f.source_framework),
            ("target_framework", &f.target_framework),
        ] {
            if let Some(fw) = fw.as_deref() {
                if !crate::io::rigfile::FRAMEWORKS.contains(&fw) {
                    return Err(Error::parse(
                        path,
                        Some(line_of(field)).filter(|&l| l > 0),
                        format!(
                            "field `{field}` = \"{fw}\" is not a framework; expected one of {}",
                            crate::io::rigfile::FRAMEWORKS.join(", ")
                        ),
                    ));
                }
            }
        }
        // Keep the order of the file.
        let mut pairs: Vec<(String, String, usize)> = f
            .map
            .into_iter()
            .map(|(s, t)| {
                let l = line_of(&s);
                (s, t, l)
            })
            .collect();
        pairs.sort_by_key(|p| p.2);
        Ok(ControlMap {
            pairs,
            source_framework: f.source_framework,
            target_framework: f.target_framework,
            path: path.to_path_buf(),
        })
    }

    fn err(&self, line: usize, msg: String) -> Error {
        Error::parse(&self.path, (line > 0).then_some(line), msg)
    }
}

/// How the source columns were routed.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RetargetReport {
    /// (source, target) per routed source column.
    pub routes: Vec<(String, String)>,
    /// (source, target, weight) of the routes found through the ARKit alias table
    /// ([`crate::arkit`]): a name spelled another way (`browDownLeft` → `browDown_L`), a half
    /// onto the whole shape (averaged: weight 1/2), a whole onto both halves.
    pub aliased: Vec<(String, String, f64)>,
    /// Target controls no source drives (held at 0).
    pub undriven: Vec<String>,
    /// Number of values clamped to the target's bounds.
    pub clamped: usize,
}

/// Retargets `frames` (frames × `source_names`) onto `target`: one row of the target's
/// controls per frame. `source_framework`, when known (a source rig was given), must be the
/// target's framework, as must the map's declared frameworks.
pub fn retarget(
    source_names: &[String],
    frames: &[Vec<f64>],
    target: &dyn Rig,
    map: Option<&ControlMap>,
    source_framework: Option<crate::rig::Framework>,
) -> Result<(Vec<Vec<f64>>, RetargetReport)> {
    check_frameworks(target, map, source_framework)?;
    if let Some(m) = map {
        check_map_entries(m, source_names, target)?;
    }
    let mut report = RetargetReport::default();
    let route = routes(source_names, target, map, &mut report)?;
    let n = target.n_controls();
    report.undriven = (0..n)
        .filter(|j| !route.iter().flatten().any(|(k, _)| k == j))
        .map(|j| target.control_names()[j].clone())
        .collect();
    let out = apply_routes(frames, source_names.len(), &route, target, &mut report)?;
    Ok((out, report))
}

/// The source rig's framework (when known) and the map's declared frameworks must be the
/// target's.
fn check_frameworks(
    target: &dyn Rig,
    map: Option<&ControlMap>,
    source_framework: Option<crate::rig::Framework>,
) -> Result<()> {
    let tf = target.framework();
    if let Some(sf) = source_framework {
        if sf != tf {
            return Err(Error::invalid(format!(
                "the source rig is a {sf} rig and the target a {tf} rig: retargeting across frameworks is not supported; give a target rig of the {sf} framework"
            )));
        }
    }
    if let Some(m) = map {
        for (side, fw) in [
            ("source", &m.source_framework),
            ("target", &m.target_framework),
        ] {
            if let Some(fw) = fw {
                let other = if side == "source" {
                    source_framework
                } else {
                    Some(tf)
                };
                if let Some(o) = other {
                    if o.name() != fw.as_str() {
                        return Err(m.err(
                            0,
                            format!("field `{side}_framework`: the map is for {fw} rigs, the {side} rig is a {o} rig; retargeting across frameworks is not supported"),
                        ));
                    }
                }
            }
        }
    }
    Ok(())
}

/// Every map entry names a source control and a control of the target rig.
fn check_map_entries(m: &ControlMap, source_names: &[String], target: &dyn Rig) -> Result<()> {
    for (s, t, line) in &m.pairs {
        if !source_names.contains(s) {
            return Err(m.err(
                *line,
                format!(
                    "map entry `{s}`: not a source control (source controls: {})",
                    source_names.join(", ")
                ),
            ));
        }
        if target.control_index(t).is_none() {
            return Err(m.err(
                *line,
                format!(
                    "map entry `{s} = \"{t}\"`: the target rig has no control `{t}` (known: {})",
                    target.control_names().join(", ")
                ),
            ));
        }
    }
    Ok(())
}

/// The (target control, weight) pairs each source control drives: its map entry, the target
/// control of the same name, or its ARKit aliases (recorded in `report`).
fn routes(
    source_names: &[String],
    target: &dyn Rig,
    map: Option<&ControlMap>,
    report: &mut RetargetReport,
) -> Result<Vec<Vec<(usize, f64)>>> {
    let mut route: Vec<Vec<(usize, f64)>> = Vec::with_capacity(source_names.len());
    // Source names neither mapped nor target controls go through the ARKit alias table.
    let unrouted: Vec<String> = source_names
        .iter()
        .filter(|s| {
            map.is_none_or(|m| !m.pairs.iter().any(|p| &p.0 == *s))
                && target.control_index(s).is_none()
        })
        .cloned()
        .collect();
    let auto = crate::arkit::auto_map(&unrouted, target.control_names());
    for s in source_names {
        let mapped = map.and_then(|m| m.pairs.iter().find(|p| &p.0 == s).map(|p| p.1.clone()));
        let t = match mapped {
            Some(t) => t,
            None if target.control_index(s).is_some() => s.clone(),
            None => {
                let k = unrouted.iter().position(|u| u == s).unwrap_or(0);
                let r = auto.get(k).cloned().unwrap_or_default();
                if r.is_empty() {
                    return Err(Error::invalid(format!(
                        "source control `{s}` is neither mapped{} nor a control of the target rig (under any ARKit spelling); add it to the map (`{s} = \"<target control>\"`)",
                        map.map(|m| format!(" in {}", m.path.display())).unwrap_or_else(|| " (no --map)".into())
                    )));
                }
                for &(j, w) in &r {
                    let t = target.control_names()[j].clone();
                    report.routes.push((s.clone(), t.clone()));
                    report.aliased.push((s.clone(), t, w));
                }
                route.push(r);
                continue;
            }
        };
        let j = target.control_index(&t).unwrap_or(0);
        route.push(vec![(j, 1.0)]);
        report.routes.push((s.clone(), t));
    }
    Ok(route)
}

/// One row of target controls per source frame: the routed sum of the frame's values, clamped
/// to the target's bounds (clamps counted in `report`).
fn apply_routes(
    frames: &[Vec<f64>],
    n_source: usize,
    route: &[Vec<(usize, f64)>],
    target: &dyn Rig,
    report: &mut RetargetReport,
) -> Result<Vec<Vec<f64>>> {
    let n = target.n_controls();
    let bounds = target.bounds();
    let mut out = Vec::with_capacity(frames.len());
    for (f, row) in frames.iter().enumerate() {
        if row.len() != n_source {
            return Err(Error::shape(
                format!("source frame {f}"),
                n_source,
                row.len(),
            ));
        }
        let mut c = vec![0.0; n];
        for (r, v) in route.iter().zip(row) {
            for &(j, w) in r {
                c[j] += w * v;
            }
        }
        for (j, x) in c.iter_mut().enumerate() {
            let y = x.clamp(bounds[j].0, bounds[j].1);
            if y != *x {
                report.clamped += 1;
                *x = y;
            }
        }
        out.push(c);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn by_name_and_map() {
        let rig = crate::rig::demo::demo_rig();
        let names = vec!["jawOpen".to_string(), "a".to_string()];
        let frames = vec![vec![0.5, 0.25]];
        let e = retarget(&names, &frames, &rig, None, None).unwrap_err();
        assert!(e.to_string().contains("`a`"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.toml");
        std::fs::write(&p, "[map]\na = \"mouthPucker\"\n").unwrap();
        let m = ControlMap::load(&p).unwrap();
        let (out, rep) = retarget(&names, &frames, &rig, Some(&m), None).unwrap();
        let j = rig.control_index("mouthPucker").unwrap();
        assert_eq!(out[0][j], 0.25);
        assert_eq!(out[0][rig.control_index("jawOpen").unwrap()], 0.5);
        assert_eq!(rep.undriven.len(), rig.n_controls() - 2);
        std::fs::write(&p, "[map]\na = \"nope\"\n").unwrap();
        let m = ControlMap::load(&p).unwrap();
        let e = retarget(&names, &frames, &rig, Some(&m), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("m.toml:2") && e.contains("nope"), "{e}");
        let e = retarget(
            &names,
            &frames,
            &rig,
            None,
            Some(crate::rig::Framework::Linear),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("framework"), "{e}");
    }
}
