//! The report sections of the pipeline's commands, built from their library reports.

use super::raster::{render_heatmaps, HeatPanel};
use super::{
    BarSeries, Bars, Chart, Curves, Figure, LineSeries, MapPanel, Maps, Panel, PathPanel, Paths,
    Report, Section, Table,
};
use crate::calibrate::CalibrationReport;
use crate::error::Result;
use crate::finetune::FinetuneReport;
use crate::metrics::EvalReport;
use crate::paper::linear::TracePoint;
use crate::rig::{Rig, RigExt};
use crate::track::SequenceSummary;

fn f4(x: f64) -> String {
    format!("{x:.4}")
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        0.0
    } else {
        s / n as f64
    }
}

/// Simon-Says calibration (`facecal calibrate --report`): per-expression geometry error
/// before/after, masked and whole, and the spurious controls that c⁺ found.
pub fn calibration(r: &CalibrationReport, seconds: f64) -> Section {
    let names: Vec<String> = r.expressions.iter().map(|e| e.name.clone()).collect();
    let bars = |title: &str, b: fn(&crate::calibrate::ExpressionReport) -> (f64, f64)| {
        Chart::Bars(Bars {
            title: title.into(),
            y_label: "RMS per-vertex error".into(),
            categories: names.clone(),
            series: vec![
                BarSeries {
                    name: "before".into(),
                    values: r.expressions.iter().map(|e| b(e).0).collect(),
                },
                BarSeries {
                    name: "after".into(),
                    values: r.expressions.iter().map(|e| b(e).1).collect(),
                },
            ],
        })
    };
    let rows = r
        .expressions
        .iter()
        .map(|e| {
            vec![
                e.name.clone(),
                f4(e.masked_before),
                f4(e.masked_after),
                f4(e.whole_before),
                f4(e.whole_after),
                e.mask_points.to_string(),
                e.alignment
                    .as_ref()
                    .map_or("-".into(), |a| format!("{:.3}°", a.rotation_deg)),
                serde_json::to_value(e.decision)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default(),
                e.reason.clone(),
            ]
        })
        .collect();
    Section {
        id: "calibration".into(),
        order: 10,
        title: "Simon-Says calibration (Eq. 33)".into(),
        command: super::command_line(),
        key_numbers: vec![
            ("solve".into(), r.method.clone()),
            ("free parameters".into(), r.free_parameters.to_string()),
            (
                "mean masked error before → after".into(),
                format!(
                    "{} → {}",
                    f4(mean(r.expressions.iter().map(|e| e.masked_before))),
                    f4(mean(r.expressions.iter().map(|e| e.masked_after)))
                ),
            ),
            (
                "neutral replaced by the capture".into(),
                r.neutral_replaced.to_string(),
            ),
            (
                "capture noise σ (estimated)".into(),
                r.noise
                    .as_ref()
                    .map_or("–".into(), |n| format!("{:.4} ({})", n.sigma, n.source)),
            ),
            (
                "prior weight λ, shapes / neutral".into(),
                format!(
                    "{} / {}",
                    r.shapes_prior
                        .as_ref()
                        .map_or("none".into(), |p| format!("{:.3}", p.lambda)),
                    r.neutral_prior
                        .as_ref()
                        .map_or("none".into(), |p| format!("{:.3}", p.lambda))
                ),
            ),
            ("captures kept / mistaken / down-weighted".into(), {
                let count = |d| r.expressions.iter().filter(|e| e.decision == d).count();
                use crate::calibrate::Decision;
                format!(
                    "{} / {} / {}",
                    count(Decision::Kept),
                    count(Decision::Mistaken),
                    count(Decision::DownWeighted)
                )
            }),
            ("seconds".into(), format!("{seconds:.2}")),
        ],
        tables: vec![Table {
            title: "Per expression: the fit, and what calibration made of each capture".into(),
            header: [
                "expression",
                "masked before",
                "masked after",
                "whole before",
                "whole after",
                "mask points",
                "alignment",
                "decision",
                "why",
            ]
            .map(String::from)
            .to_vec(),
            rows,
        }],
        figures: vec![
            Figure {
                file: "calibration_masked.png".into(),
                caption: "Masked geometry error per expression, before and after calibration \
                          (what Eq. 33 minimises)."
                    .into(),
                chart: Some(bars("Masked error per expression", |e| {
                    (e.masked_before, e.masked_after)
                })),
            },
            Figure {
                file: "calibration_whole.png".into(),
                caption: "Whole-face geometry error per expression. Outside the masks the \
                          calibrated rig is not asked to match the capture, so it may stay high."
                    .into(),
                chart: Some(bars("Whole-face error per expression", |e| {
                    (e.whole_before, e.whole_after)
                })),
            },
        ],
    }
}

/// Tracker fine-tuning (`facecal finetune --report`): per stage, the primary and spurious
/// control errors per expression before/after (Figures 8-15) and the loss curves.
pub fn finetune(r: &FinetuneReport, seconds: f64) -> Section {
    let mut figures = Vec::new();
    let mut rows = Vec::new();
    for s in &r.stages {
        for (kind, b, a) in [
            ("primary", &s.before.primary, &s.after.primary),
            ("spurious", &s.before.spurious, &s.after.spurious),
        ] {
            figures.push(Figure {
                file: format!("finetune_stage{}_{kind}.png", s.stage),
                caption: format!(
                    "Stage {}: {kind} control error ‖T(v⁺) − c⁺‖ per expression, before and after{}.",
                    s.stage,
                    if s.reverted {
                        " (the stage raised the error and was reverted)"
                    } else {
                        ""
                    }
                ),
                chart: Some(Chart::Bars(Bars {
                    title: format!("Stage {}: {kind} control error", s.stage),
                    y_label: "L2 control error".into(),
                    categories: s.before.names.clone(),
                    series: vec![
                        BarSeries {
                            name: "before".into(),
                            values: b.clone(),
                        },
                        BarSeries {
                            name: "after".into(),
                            values: a.clone(),
                        },
                    ],
                })),
            });
        }
        rows.push(vec![
            s.stage.to_string(),
            f4(s.before.total()),
            f4(s.after.total()),
            f4(s.before.primary.iter().map(|x| x * x).sum::<f64>().sqrt()),
            f4(s.after.primary.iter().map(|x| x * x).sum::<f64>().sqrt()),
            f4(s.before.spurious.iter().map(|x| x * x).sum::<f64>().sqrt()),
            f4(s.after.spurious.iter().map(|x| x * x).sum::<f64>().sqrt()),
            s.loss.len().to_string(),
            s.reverted.to_string(),
            s.spurious_controls.join(" "),
        ]);
    }
    let loss_panels: Vec<Panel> = r
        .stages
        .iter()
        .filter(|s| !s.loss.is_empty())
        .map(|s| Panel {
            title: format!("stage {}", s.stage),
            series: vec![LineSeries {
                name: "loss".into(),
                y: s.loss.clone(),
                color: 0,
                dashed: false,
            }],
        })
        .collect();
    if !loss_panels.is_empty() {
        figures.push(Figure {
            file: "finetune_loss.png".into(),
            caption: "Fine-tuning loss (Eq. 35) per iteration of each stage.".into(),
            chart: Some(Chart::Curves(Curves {
                title: "Loss per iteration".into(),
                x_label: "iteration".into(),
                panels: loss_panels,
            })),
        });
    }
    let (first, last) = (r.stages.first(), r.stages.last());
    Section {
        id: "finetune".into(),
        order: 20,
        title: "Tracker fine-tuning (Eq. 35, four stages)".into(),
        command: super::command_line(),
        key_numbers: vec![
            (
                "Simon-Says control error, start → end".into(),
                format!(
                    "{} → {}",
                    first.map_or("-".into(), |s| f4(s.before.total())),
                    last.map_or("-".into(), |s| f4(s.after.total()))
                ),
            ),
            ("stages".into(), r.stages.len().to_string()),
            ("seconds".into(), format!("{seconds:.2}")),
        ],
        tables: vec![Table {
            title: "Per stage (L2 over expressions)".into(),
            header: [
                "stage",
                "total before",
                "total after",
                "primary before",
                "primary after",
                "spurious before",
                "spurious after",
                "iterations",
                "reverted",
                "spurious controls",
            ]
            .map(String::from)
            .to_vec(),
            rows,
        }],
        figures,
    }
}

/// Small multiples of per-frame control curves: for each picked control, one line per run
/// (solid) and the truth (dashed) if given. Picks the `k` controls with the largest error
/// against the truth (or the largest activity without truth).
pub fn control_curves(
    title: &str,
    names: &[String],
    runs: &[(&str, &[Vec<f64>])],
    truth: Option<&[Vec<f64>]>,
    k: usize,
) -> Curves {
    let n = names.len();
    let score = |j: usize| -> f64 {
        runs.iter()
            .map(|(_, f)| {
                f.iter()
                    .enumerate()
                    .map(|(t, row)| {
                        let g = truth.and_then(|tr| tr.get(t)).map_or(0.0, |r| r[j]);
                        let v = row.get(j).copied().unwrap_or(0.0);
                        if truth.is_some() {
                            (v - g).abs() + 0.5 * g.abs()
                        } else {
                            v.abs()
                        }
                    })
                    .filter(|x| x.is_finite())
                    .sum::<f64>()
            })
            .sum()
    };
    let scores: Vec<f64> = (0..n).map(score).collect();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    order.truncate(k);
    let panels = order
        .iter()
        .map(|&j| {
            let mut series: Vec<LineSeries> = runs
                .iter()
                .enumerate()
                .map(|(ri, (name, f))| LineSeries {
                    name: (*name).into(),
                    y: f.iter()
                        .map(|r| r.get(j).copied().unwrap_or(f64::NAN))
                        .collect(),
                    color: ri,
                    dashed: false,
                })
                .collect();
            if let Some(tr) = truth {
                series.push(LineSeries {
                    name: "truth".into(),
                    y: tr
                        .iter()
                        .map(|r| r.get(j).copied().unwrap_or(f64::NAN))
                        .collect(),
                    color: 7,
                    dashed: true,
                });
            }
            Panel {
                title: names[j].clone(),
                series,
            }
        })
        .collect();
    Curves {
        title: title.into(),
        x_label: "frame".into(),
        panels,
    }
}

/// Tracking (`facecal track --report`): the summary and the curves of the most active controls.
pub fn track(names: &[String], controls: &[Vec<f64>], s: &SequenceSummary) -> Section {
    let failed: Vec<String> = s
        .failed
        .iter()
        .map(|(f, why)| format!("{f}: {why}"))
        .collect();
    Section {
        id: "track".into(),
        order: 30,
        title: "Tracking".into(),
        command: super::command_line(),
        key_numbers: vec![
            ("frames".into(), s.frames.to_string()),
            ("frames per second".into(), format!("{:.0}", s.fps)),
            (
                "mean / max squared residual per point".into(),
                format!("{:.3e} / {:.3e}", s.mean_residual, s.max_residual),
            ),
            ("restarted frames".into(), format!("{:?}", s.restarted)),
            (
                "failed frames (replaced by their neighbours)".into(),
                if failed.is_empty() {
                    "none".into()
                } else {
                    failed.join("; ")
                },
            ),
        ],
        tables: vec![],
        figures: vec![Figure {
            file: "track_controls.png".into(),
            caption: "Tracked control curves of the most active controls.".into(),
            chart: Some(Chart::Curves(control_curves(
                "Tracked controls",
                names,
                &[("tracked", controls)],
                None,
                9,
            ))),
        }],
    }
}

/// Metrics against the ground truth (`facecal eval --report`, and the demo's runs).
pub fn eval(
    id: &str,
    title: &str,
    r: &EvalReport,
    names: &[String],
    tracked: &[Vec<f64>],
    truth: &[Vec<f64>],
) -> Section {
    let mut per: Vec<&crate::metrics::ControlMetrics> = r.per_control.iter().collect();
    per.sort_by(|a, b| b.mae.total_cmp(&a.mae));
    per.truncate(40);
    let mut key_numbers = vec![
        (
            "frames × controls".into(),
            format!("{} × {}", r.frames, r.controls),
        ),
        ("control MAE".into(), f4(r.mae)),
        ("control L2 per frame".into(), f4(r.l2)),
        ("primary entries MAE (truth ≠ 0)".into(), f4(r.primary.mae)),
        (
            "spurious entries MAE (truth = 0)".into(),
            f4(r.spurious.mae),
        ),
        (
            "tweaker controls MAE".into(),
            format!("{} ({} tweakers)", f4(r.tweaker_controls.mae), r.n_tweakers),
        ),
        (
            "active controls per frame, tracked / truth".into(),
            format!("{:.2} / {:.2}", r.sparsity_tracked, r.sparsity_truth),
        ),
        ("false activations".into(), r.false_activations.to_string()),
    ];
    if let Some(g) = &r.geometry {
        key_numbers.push((
            "geometry RMS per vertex, mean / max (frame)".into(),
            format!("{} / {} ({})", f4(g.rms_mean), f4(g.rms_max), g.worst_frame),
        ));
    }
    Section {
        id: id.into(),
        order: 40,
        title: title.into(),
        command: super::command_line(),
        key_numbers,
        tables: vec![],
        figures: vec![
            Figure {
                file: format!("{id}_per_control.png"),
                caption: "Mean absolute error per control (the 40 largest).".into(),
                chart: Some(Chart::Bars(Bars {
                    title: "MAE per control".into(),
                    y_label: "mean absolute error".into(),
                    categories: per.iter().map(|c| c.name.clone()).collect(),
                    series: vec![BarSeries {
                        name: "MAE".into(),
                        values: per.iter().map(|c| c.mae).collect(),
                    }],
                })),
            },
            Figure {
                file: format!("{id}_curves.png"),
                caption: "Per-frame control curves, tracked (solid) vs truth (dashed), for the \
                          controls with the largest error."
                    .into(),
                chart: Some(Chart::Curves(control_curves(
                    "Tracked vs truth",
                    names,
                    &[("tracked", tracked)],
                    Some(truth),
                    9,
                ))),
            },
        ],
    }
}

/// Renders a geometry-error heat map (one panel per (name, per-vertex values), drawn on the
/// rig's rest shape under θ) into the report folder and returns its figure. None when the rig
/// has no mesh (e.g. joint-DOF outputs).
pub fn heatmap_figure(
    report: &Report,
    file: &str,
    title: &str,
    rig: &dyn Rig,
    theta: &[f64],
    panels: &[(&str, Vec<f64>)],
) -> Result<Option<Figure>> {
    let Some(topo) = rig.topology() else {
        return Ok(None);
    };
    let rest = rig.rest(theta);
    if rest.len() != 3 * rig.n_points() {
        return Ok(None);
    }
    let tris = topo.triangles();
    let vmax = panels
        .iter()
        .flat_map(|(_, v)| v.iter().copied())
        .filter(|x| x.is_finite())
        .fold(0.0, f64::max);
    let hp: Vec<HeatPanel> = panels
        .iter()
        .map(|(name, v)| HeatPanel {
            name,
            points: &rest,
            values: v,
        })
        .collect();
    let png = render_heatmaps(title, &tris, &hp, vmax, "distance", 360)?;
    report.write_image(file, &png)?;
    Ok(Some(Figure {
        file: file.into(),
        caption: format!(
            "{title}: mean per-vertex distance of R(T(v)) to the frames, on the rest shape \
             (front view, shared colour scale 0 … {vmax:.4})."
        ),
        chart: None,
    }))
}

/// The quality sweep (`facecal experiment --report`): the summary table, control MAE per rig
/// and noise level (bars), and the ratios to the fitted rig.
pub fn experiment(
    _r: &Report,
    rows: &[crate::experiment::SummaryRow],
    cells: &[crate::experiment::Cell],
) -> Result<Section> {
    Ok(Section {
        id: "experiment".into(),
        order: 5,
        title:
            "facecal experiment: template / fitted / calibrated / fine-tuned / true / oracle rigs"
                .into(),
        command: super::command_line(),
        key_numbers: experiment_key_numbers(rows, cells),
        tables: vec![summary_table(rows), trials_table(cells)],
        figures: experiment_figures(rows),
    })
}

/// A value to 4 decimals, "–" for none.
fn opt4(v: Option<f64>) -> String {
    v.map_or("–".to_string(), f4)
}

/// The summary table of the sweep: one row per rig and noise level.
fn summary_table(rows: &[crate::experiment::SummaryRow]) -> Table {
    use crate::experiment::{lookup, RIGS};
    let opt = opt4;
    let mut header: Vec<String> = vec!["rig".into(), "noise".into(), "seeds".into()];
    header.extend(RIGS.iter().map(|r| format!("MAE {r}")));
    header.extend(
        [
            "calibrated / fitted",
            "fine-tuned / fitted",
            "oracle / fitted",
            "worst take calibrated / fitted",
            "calibrated → oracle gap closed by fine-tuning",
            "shape error calibrated / fitted",
            "spurious MAE fitted",
            "spurious MAE calibrated",
            "spurious MAE fine-tuned",
            "geometry RMS fitted",
            "geometry RMS calibrated",
            "geometry RMS fine-tuned",
            "noise estimate / truth",
        ]
        .map(String::from),
    );
    let table_rows: Vec<Vec<String>> = rows
        .iter()
        .map(|row| {
            let mut v = vec![
                row.rig.clone(),
                format!("{}", row.noise_level),
                row.seeds.to_string(),
            ];
            v.extend(RIGS.iter().map(|r| opt(lookup(&row.control_mae, r))));
            v.push(opt(lookup(&row.mae_ratio_to_fitted, "calibrated")));
            v.push(opt(lookup(&row.mae_ratio_to_fitted, "fine-tuned")));
            v.push(opt(lookup(&row.mae_ratio_to_fitted, "oracle")));
            v.push(opt(row
                .worst_take_ratio
                .is_finite()
                .then_some(row.worst_take_ratio)));
            v.push(if row.gap_closed.is_finite() {
                format!("{:.0}%", 100.0 * row.gap_closed)
            } else {
                "–".into()
            });
            v.push(opt(lookup(&row.shape_ratio_to_fitted, "calibrated")));
            for r in ["fitted", "calibrated", "fine-tuned"] {
                v.push(opt(lookup(&row.spurious_mae, r)));
            }
            for r in ["fitted", "calibrated", "fine-tuned"] {
                v.push(opt(lookup(&row.geometry_rms, r)));
            }
            v.push(if row.noise_estimate_ratio.is_finite() {
                format!("{:.3}", row.noise_estimate_ratio)
            } else {
                "–".into()
            });
            v
        })
        .collect();
    Table {
        title: format!(
            "Summary (means over seeds; MAE over the {} takes)",
            crate::experiment::TAKES.join(", ")
        ),
        header,
        rows: table_rows,
    }
}

/// Control MAE per rig at each noise level, and the ratios to the fitted rig (bars).
fn experiment_figures(rows: &[crate::experiment::SummaryRow]) -> Vec<Figure> {
    use crate::experiment::lookup;
    let mut levels: Vec<f64> = rows.iter().map(|r| r.noise_level).collect();
    levels.dedup();
    levels.sort_by(f64::total_cmp);
    levels.dedup();
    let mut rig_names: Vec<String> = Vec::new();
    for r in rows {
        if !rig_names.contains(&r.rig) {
            rig_names.push(r.rig.clone());
        }
    }
    let row_of =
        |rig: &str, level: f64| rows.iter().find(|r| r.rig == rig && r.noise_level == level);
    let mut figures = Vec::new();
    for &level in &levels {
        figures.push(Figure {
            file: format!("experiment_mae_noise_{level}.png"),
            caption: format!(
                "Control MAE at noise {level} (relative to a 15 cm face), mean over seeds and \
                 takes; the template rig (the template's neutral) is left out of the scale."
            ),
            chart: Some(Chart::Bars(Bars {
                title: format!("Control MAE, noise {level}"),
                y_label: "mean absolute control error".into(),
                categories: rig_names.clone(),
                series: ["fitted", "calibrated", "fine-tuned", "true", "oracle"]
                    .iter()
                    .map(|t| BarSeries {
                        name: t.to_string(),
                        values: rig_names
                            .iter()
                            .map(|r| {
                                row_of(r, level)
                                    .and_then(|x| lookup(&x.control_mae, t))
                                    .unwrap_or(f64::NAN)
                            })
                            .collect(),
                    })
                    .collect(),
            })),
        });
    }
    let cats: Vec<String> = rows
        .iter()
        .map(|r| format!("{} {}", r.rig, r.noise_level))
        .collect();
    figures.push(Figure {
        file: "experiment_ratio_to_fitted.png".into(),
        caption: "Control MAE relative to the fitted rig (mean of per-seed ratios; below 1: \
                  better than the template's shapes on the captured neutral)."
            .into(),
        chart: Some(Chart::Bars(Bars {
            title: "Control MAE / fitted rig".into(),
            y_label: "ratio to the fitted rig".into(),
            categories: cats,
            series: ["calibrated", "fine-tuned", "true", "oracle"]
                .iter()
                .map(|t| BarSeries {
                    name: t.to_string(),
                    values: rows
                        .iter()
                        .map(|r| lookup(&r.mae_ratio_to_fitted, t).unwrap_or(f64::NAN))
                        .collect(),
                })
                .collect(),
        })),
    });
    figures
}

/// The trial count and every row's calibrated / fitted and fine-tuned / fitted ratios.
fn experiment_key_numbers(
    rows: &[crate::experiment::SummaryRow],
    cells: &[crate::experiment::Cell],
) -> Vec<(String, String)> {
    use crate::experiment::lookup;
    let mut key_numbers = vec![("trials".to_string(), cells.len().to_string())];
    for row in rows {
        if let Some(v) = lookup(&row.mae_ratio_to_fitted, "calibrated") {
            key_numbers.push((
                format!("{} noise {}: calibrated / fitted", row.rig, row.noise_level),
                format!("{v:.3}"),
            ));
        }
        if let Some(v) = lookup(&row.mae_ratio_to_fitted, "fine-tuned") {
            key_numbers.push((
                format!("{} noise {}: fine-tuned / fitted", row.rig, row.noise_level),
                format!("{v:.3}"),
            ));
        }
    }
    key_numbers
}

/// One row per trial: its MAE per rig and the noise, estimated and true.
fn trials_table(cells: &[crate::experiment::Cell]) -> Table {
    use crate::experiment::RIGS;
    let opt = opt4;
    let cell_rows = cells
        .iter()
        .map(|c| {
            let t = &c.trial;
            let mut v = vec![
                c.rig.clone(),
                format!("{}", c.noise_level),
                t.seed.to_string(),
            ];
            v.extend(RIGS.iter().map(|r| opt(t.mean(r, |s| s.control_mae))));
            v.push(opt(t.noise_estimate().map(|n| n.sigma)));
            v.push(format!("{:.4}", t.noise));
            v
        })
        .collect();
    let mut cell_header: Vec<String> = vec!["rig".into(), "noise".into(), "seed".into()];
    cell_header.extend(RIGS.iter().map(|r| format!("MAE {r}")));
    cell_header.push("σ̂".into());
    cell_header.push("σ".into());
    Table {
        title: "Every trial".into(),
        header: cell_header,
        rows: cell_rows,
    }
}

/// Every `every`-th point of a trace and its last, at most about `max` of them.
fn thin<T>(v: &[T], max: usize) -> Vec<&T> {
    if v.is_empty() {
        return Vec::new();
    }
    let every = v.len().div_ceil(max.max(1)).max(1);
    let mut out: Vec<&T> = v.iter().step_by(every).collect();
    if (v.len() - 1) % every != 0 {
        out.extend(v.last());
    }
    out
}

/// Rows of L_Δ samples, at most `max_rows`: consecutive samples binned, each bin's column the
/// geometric mean of its positive values. Returns the rows and the samples per bin.
fn bin_rows(samples: &[Vec<f64>], max_rows: usize) -> (Vec<Vec<f64>>, usize) {
    let per = samples.len().div_ceil(max_rows.max(1)).max(1);
    let rows = samples
        .chunks(per)
        .map(|chunk| {
            let k = chunk.first().map_or(0, |s| s.len());
            (0..k)
                .map(|j| {
                    let logs: Vec<f64> = chunk
                        .iter()
                        .map(|s| s[j])
                        .filter(|x| *x > 0.0 && x.is_finite())
                        .map(f64::log10)
                        .collect();
                    if logs.is_empty() {
                        f64::NAN
                    } else {
                        10f64.powf(logs.iter().sum::<f64>() / logs.len() as f64)
                    }
                })
                .collect()
        })
        .collect();
    (rows, per)
}

/// Figures 1-3: one descent of Section 3.3 as trajectories of the tracked controls (the
/// columns of C) and of Â, colour-coded by step, the solution marked.
fn singularity_paths(t: &crate::paper::linear::SingularityTrace, title: &str) -> Paths {
    let pts = thin(&t.trace, 600);
    let step: Vec<f64> = pts.iter().map(|p| p.step as f64).collect();
    let panel =
        |title: String, xl: String, yl: String, f: &dyn Fn(&TracePoint) -> [f64; 2], m| PathPanel {
            title,
            x_label: xl,
            y_label: yl,
            x: pts.iter().map(|p| f(p)[0]).collect(),
            y: pts.iter().map(|p| f(p)[1]).collect(),
            step: step.clone(),
            marks: vec![m],
        };
    let panels = if t.dim == 1 {
        vec![panel(
            "tracked control C against Â".into(),
            "C".into(),
            "Â".into(),
            &|p| [p.controls[0][0], p.theta[0]],
            [t.controls[0][0], t.truth[0]],
        )]
    } else {
        let n = t.dim;
        let mut v = Vec::new();
        for k in 0..t.controls.len() {
            v.push(panel(
                format!("column {} of C", k + 1),
                format!("c_1{}", k + 1),
                format!("c_2{}", k + 1),
                &move |p| [p.controls[k][0], p.controls[k][1]],
                [t.controls[k][0], t.controls[k][1]],
            ));
        }
        for j in 0..n {
            v.push(panel(
                format!("column {} of Â", j + 1),
                format!("Â_1{}", j + 1),
                format!("Â_2{}", j + 1),
                &move |p| [p.theta[j], p.theta[n + j]],
                [t.truth[j], t.truth[n + j]],
            ));
        }
        v
    };
    Paths {
        title: title.into(),
        color_label: "step".into(),
        panels,
    }
}

/// `facecal paper linear --report`: supplement Section 3's iteration counts and Figures 1-4,
/// with the two Table 4 runs' residual and ‖Â‖ against the step.
pub fn paper_linear(run: &crate::paper::linear::LinearRun, seconds: f64) -> Section {
    use crate::paper::linear::PAPER_RESIDUAL_TOL;
    let r = &run.report;
    let at = or_dash;
    let mut figures = singularity_figures(run);
    figures.push(fd_sweep_figure(run));
    figures.push(table4_figure(run));
    let rows = linear_rows(r);
    let ratio_rows = r
        .ratios
        .iter()
        .map(|(k, q)| {
            vec![
                k.clone(),
                q.paper_tol.map_or("–".into(), |x| format!("{x:.2}")),
                format!("{:.2}", q.tight),
            ]
        })
        .collect();
    let t4r = &r.ratios["table4_without_over_with_dvhat"];
    Section {
        id: "paper_linear".into(),
        order: 90,
        title: "Supplement Section 3: the linear examples".into(),
        command: super::command_line(),
        key_numbers: vec![
            (
                "Table 4 steps to residual < paper tolerance, γ1 only / with ∂v̂/∂θ".into(),
                format!(
                    "{} / {} (tolerance {PAPER_RESIDUAL_TOL:e})",
                    at(r.table4["gamma1"].iters_paper_tol),
                    at(r.table4["gamma1_dvhat"].iters_paper_tol)
                ),
            ),
            (
                "Table 4 ratio without / with ∂v̂/∂θ (paper tolerance, tight rule)".into(),
                format!(
                    "{} / {:.2}",
                    t4r.paper_tol.map_or("–".into(), |x| format!("{x:.2}")),
                    t4r.tight
                ),
            ),
            (
                "spectral radius of the γ1-only iteration at the optimum (without / with ∂v̂/∂θ)"
                    .into(),
                format!(
                    "{:.5} / {:.5}",
                    r.table4_analysis.without_dvhat.spectral_radius,
                    r.table4_analysis.with_dvhat.spectral_radius
                ),
            ),
            ("time".into(), format!("{seconds:.1} s")),
        ],
        tables: vec![
            Table {
                title: "Tables 3-6: residual and steps".into(),
                header: [
                    "table",
                    "run",
                    "residual",
                    "steps @ paper tol",
                    "steps (tight)",
                ]
                .map(String::from)
                .to_vec(),
                rows,
            },
            Table {
                title: "Iteration ratios".into(),
                header: ["ratio", "@ paper tol", "tight"].map(String::from).to_vec(),
                rows: ratio_rows,
            },
        ],
        figures,
    }
}

/// "–" for none.
fn or_dash(x: Option<usize>) -> String {
    x.map_or("–".to_string(), |n| n.to_string())
}

/// Figures 1-3: the singularity runs' paths.
fn singularity_figures(run: &crate::paper::linear::LinearRun) -> Vec<Figure> {
    let mut figures = Vec::new();
    let captions = [
        (
            "scalar_start_one",
            "paper_linear_fig1.png",
            "Figure 1: (c, v) = (1, −1) from Â₀ = 1",
            "Section 3.3, γ1 descent on one pair from Â₀ = 1: the tracked control C goes to 0 \
             while Â grows without bound (the cross marks the solution C = 1, Â = −1, which \
             the descent cannot reach).",
        ),
        (
            "start_identity",
            "paper_linear_fig2.png",
            "Figure 2: Eq. 18 from Â₀ = I",
            "Section 3.3, Eq. 18 from Â₀ = I: both columns of C are driven towards 0 and every \
             entry of Â grows (crosses: the solution C of Eq. 18 and Â = −I).",
        ),
        (
            "start_eq19",
            "paper_linear_fig3.png",
            "Figure 3: Eq. 18 from the start of Eq. 19",
            "Section 3.3, Eq. 18 from the start of Eq. 19: the origin is avoided and C and Â \
             converge to the solution (crosses).",
        ),
    ];
    for (key, file, title, caption) in captions {
        if let Some(t) = run.traces.singularity.iter().find(|t| t.key == key) {
            figures.push(Figure {
                file: file.into(),
                caption: format!("{caption} Colour: step, dark blue first, yellow last."),
                chart: Some(Chart::Paths(singularity_paths(t, title))),
            });
        }
    }
    figures
}

/// Figure 4: L_Δ(s) of every finite-difference sub-iteration.
fn fd_sweep_figure(run: &crate::paper::linear::LinearRun) -> Figure {
    let r = &run.report;
    let s_names: Vec<String> = r.fd_sweep["s"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|v| format!("{:.0e}", v.as_f64().unwrap_or(f64::NAN)))
                .collect()
        })
        .unwrap_or_default();
    let mut map_panels = Vec::new();
    let mut per_bin = Vec::new();
    for (name, samples) in ["T1 (Eq. 23)", "T2 (Eq. 28)"]
        .iter()
        .zip(&run.traces.l_delta)
    {
        let (rows, per) = bin_rows(samples, 600);
        per_bin.push(format!("{per} ({name}, {} sub-iterations)", samples.len()));
        map_panels.push(MapPanel {
            title: name.to_string(),
            rows,
            span: samples.len() as f64,
        });
    }
    Figure {
        file: "paper_linear_fig4.png".into(),
        caption: format!(
            "Figure 4: L_Δ(s) of every finite-difference sub-iteration (one random direction \
             per pair and step along the runs with the exact ∂v̂/∂θ of Tables 5/6), one row per \
             sub-iteration from the top, one column per s; rows binned (geometric mean) by {}. \
             Dark blue: insensitive to s; yellow: round-off (small s) or truncation (large s, \
             T2 only, since T1's v̂ is linear in θ).",
            per_bin.join(", ")
        ),
        chart: Some(Chart::Maps(Maps {
            title: "Figure 4: L_Δ(s) per finite-difference sub-iteration".into(),
            columns: s_names,
            x_label: "s".into(),
            y_label: "sub-iteration".into(),
            value_label: "L_Δ".into(),
            panels: map_panels,
        })),
    }
}

/// Table 4's two runs against the step (every 50th step).
fn table4_figure(run: &crate::paper::linear::LinearRun) -> Figure {
    let t4 = &run.traces.table4;
    let every = t4
        .iter()
        .find_map(|(_, t)| t.get(1).map(|p| p.step))
        .unwrap_or(1)
        .max(1);
    let series = |f: &dyn Fn(&TracePoint) -> f64| -> Vec<LineSeries> {
        t4.iter()
            .enumerate()
            .map(|(i, (k, t))| LineSeries {
                name: if k == "gamma1" {
                    "γ1 only".into()
                } else {
                    "γ1 & ∂v̂/∂θ".into()
                },
                y: t.iter().filter(|p| p.step % every == 0).map(f).collect(),
                color: i,
                dashed: false,
            })
            .collect()
    };
    Figure {
        file: "paper_linear_table4.png".into(),
        caption: format!(
            "Table 4's runs (T2, γ1 only, from Â₀ = I, gradient descent lr {}): log10 of the \
             residual ‖V − ÂC + Â²C̃‖² and ‖Â‖_F against the step. Both converge; without \
             ∂v̂/∂θ the path makes a longer detour through large ‖Â‖ before it settles.",
            crate::paper::linear::LR
        ),
        chart: Some(Chart::Curves(Curves {
            title: "Table 4: residual and ‖Â‖ against the step".into(),
            x_label: format!("step ÷ {every}"),
            panels: vec![
                Panel {
                    title: "log10 residual ‖V − ÂC + Â²C̃‖²".into(),
                    series: series(&|p| p.residual.max(1e-300).log10()),
                },
                Panel {
                    title: "‖Â‖_F".into(),
                    series: series(&|p| crate::linalg::norm(&p.theta)),
                },
            ],
        })),
    }
}

/// The rows of Tables 3-6: residual and steps of every run.
fn linear_rows(r: &crate::paper::linear::LinearReport) -> Vec<Vec<String>> {
    let at = or_dash;
    let row34 = |t: &str, k: &str, row: &crate::paper::linear::Row34| {
        vec![
            t.to_string(),
            k.to_string(),
            format!("{:.3e}", row.residual),
            at(row.iters_paper_tol),
            row.iters.to_string(),
        ]
    };
    let mut rows = Vec::new();
    for (t, table) in [("3 (T1)", &r.table3), ("4 (T2)", &r.table4)] {
        for (k, row) in table {
            rows.push(row34(t, k, row));
        }
    }
    for (t, table) in [("5 (T1)", &r.table5), ("6 (T2)", &r.table6)] {
        for (k, row) in table {
            rows.push(vec![
                t.to_string(),
                k.clone(),
                format!("{:.3e}", row.residual),
                at(row.iters_paper_tol),
                row.iters.to_string(),
            ]);
        }
    }
    rows
}
