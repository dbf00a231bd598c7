//! Reports a person can look at: every long command's `--report DIR` writes one *section*
//! (key numbers, tables, charts) into DIR, and DIR/index.html shows all sections found there,
//! so several commands can share one report folder. A section is stored as
//! `DIR/<id>.section.json` together with the data of its charts, so `facecal report DIR`
//! re-renders every chart and the page from the JSON alone. Heat maps (rendered from a mesh)
//! are made by the command that has the mesh and are listed as plain images.
//!
//! Charts: [`chart`] (grouped bars, small-multiple curves, with `plotters`); heat maps:
//! [`raster`] (a small software rasteriser).

pub mod chart;
pub mod raster;
pub mod sections;

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// JSON writes NaN as `null`: read it back as NaN.
fn nan_vec<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Vec<f64>, D::Error> {
    let v: Vec<Option<f64>> = Deserialize::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
}

/// One series of a bar chart.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BarSeries {
    /// Legend entry.
    pub name: String,
    /// One value per category (NaN = no bar).
    #[serde(deserialize_with = "nan_vec")]
    pub values: Vec<f64>,
}

/// A grouped bar chart (e.g. per-expression error before/after, Figures 8-15).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Bars {
    /// Title above the chart.
    pub title: String,
    /// Label of the value axis.
    pub y_label: String,
    /// Names under the bar groups.
    pub categories: Vec<String>,
    /// The bars of each group, in legend order.
    pub series: Vec<BarSeries>,
}

/// One line of a curve panel.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LineSeries {
    /// Legend entry.
    pub name: String,
    /// One value per frame (NaN = a gap).
    #[serde(deserialize_with = "nan_vec")]
    pub y: Vec<f64>,
    /// Palette index (so "truth" keeps its colour in every panel).
    pub color: usize,
    /// Dashed line (used for the ground truth).
    pub dashed: bool,
}

/// One panel of small multiples.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Panel {
    /// Title of the panel (e.g. the control name).
    pub title: String,
    /// Its lines.
    pub series: Vec<LineSeries>,
}

/// Small multiples of line charts (e.g. per-frame control curves, tracked vs truth).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Curves {
    /// Title above the grid.
    pub title: String,
    /// Label of the x axis (bottom row).
    pub x_label: String,
    /// The panels, row by row.
    pub panels: Vec<Panel>,
}

/// One panel of trajectories: a path in the plane, each point coloured by its step.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PathPanel {
    /// Title of the panel.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis.
    pub y_label: String,
    /// x of each point (NaN = skipped).
    #[serde(deserialize_with = "nan_vec")]
    pub x: Vec<f64>,
    /// y of each point.
    #[serde(deserialize_with = "nan_vec")]
    pub y: Vec<f64>,
    /// The step of each point (its colour).
    pub step: Vec<f64>,
    /// Points marked with a black cross (e.g. the solution).
    pub marks: Vec<[f64; 2]>,
}

/// Trajectories colour-coded by step (supplement Figures 1-3): small multiples of
/// [`PathPanel`]s sharing one colour scale, the first step dark blue, the last yellow.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Paths {
    /// Title above the grid.
    pub title: String,
    /// What the colour encodes (e.g. "step").
    pub color_label: String,
    /// The panels, row by row.
    pub panels: Vec<PathPanel>,
}

/// One heat map: a matrix of values, row 0 at the top.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MapPanel {
    /// Title of the panel.
    pub title: String,
    /// The rows (each as long as the figure's columns; NaN or ≤ 0 = no value).
    pub rows: Vec<Vec<f64>>,
    /// What the rows cover along the vertical axis, which is labelled 0 … `span` from the
    /// top (the row count, or more when each row is a bin of several items).
    pub span: f64,
}

/// Heat maps side by side with one shared logarithmic colour scale (supplement Figure 4):
/// low values dark blue, high values yellow.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Maps {
    /// Title above the maps.
    pub title: String,
    /// Names of the columns (under the maps).
    pub columns: Vec<String>,
    /// Label under the column names.
    pub x_label: String,
    /// Label of the vertical axis (what a row is).
    pub y_label: String,
    /// What the colour encodes (log10 of it is shown).
    pub value_label: String,
    /// The maps, left to right.
    pub panels: Vec<MapPanel>,
}

/// The data of a chart that can be re-rendered.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Chart {
    /// Grouped bars.
    Bars(Bars),
    /// Small-multiple curves.
    Curves(Curves),
    /// Trajectories colour-coded by step.
    Paths(Paths),
    /// Heat maps.
    Maps(Maps),
}

impl Chart {
    /// Pixel size of the rendered chart.
    pub fn size(&self) -> (u32, u32) {
        match self {
            Chart::Bars(b) => ((140 + 40 * b.categories.len() as u32).clamp(640, 1800), 520),
            Chart::Curves(c) => {
                let n = c.panels.len().max(1) as u32;
                let cols = if n <= 2 { n } else { 3 };
                (1200, 50 + 230 * n.div_ceil(cols))
            }
            Chart::Paths(p) => {
                let (rows, cols) = chart::grid(p.panels.len());
                (90 + 420 * cols as u32, 50 + 380 * rows as u32)
            }
            Chart::Maps(m) => (150 + 360 * m.panels.len().max(1) as u32, 760),
        }
    }

    /// Renders the chart as PNG bytes.
    pub fn render_png(&self) -> Result<Vec<u8>> {
        let (w, h) = self.size();
        if u64::from(w) * u64::from(h) > MAX_CHART_PIXELS {
            return Err(Error::invalid(format!(
                "a chart of {w}×{h} pixels (too many panels or categories); at most {MAX_CHART_PIXELS} pixels"
            )));
        }
        let buf = match self {
            Chart::Bars(b) => chart::render_bars(b, w, h)?,
            Chart::Curves(c) => chart::render_curves(c, w, h)?,
            Chart::Paths(p) => chart::render_paths(p, w, h)?,
            Chart::Maps(m) => chart::render_maps(m, w, h)?,
        };
        chart::encode_png(&buf, w, h)
    }
}

/// The largest chart rendered (pixels): about 24 full-HD screens, 120 MB of RGB.
pub const MAX_CHART_PIXELS: u64 = 40_000_000;

/// A figure of a section: an image file in the report folder, with the chart data when it
/// can be re-rendered (None for heat maps).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Figure {
    /// File name inside the report folder (PNG).
    pub file: String,
    /// Caption: what the picture shows and how to read it.
    pub caption: String,
    /// The chart data.
    pub chart: Option<Chart>,
}

/// A table of a section.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Table {
    /// Title above the table.
    pub title: String,
    /// Column names.
    pub header: Vec<String>,
    /// Rows of cells.
    pub rows: Vec<Vec<String>>,
}

/// One command's part of a report.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Section {
    /// Identifier, also the file stem (`<id>.section.json`); a later command with the same id
    /// replaces the section.
    pub id: String,
    /// Position on the page (smaller first; ties by id).
    pub order: u32,
    /// Heading.
    pub title: String,
    /// The command line that produced it.
    pub command: String,
    /// Key numbers, shown first.
    pub key_numbers: Vec<(String, String)>,
    /// Tables.
    pub tables: Vec<Table>,
    /// Figures.
    pub figures: Vec<Figure>,
}

/// Suffix of the section files.
const SECTION_SUFFIX: &str = ".section.json";

/// The command line of this process, for the sections' provenance.
pub fn command_line() -> String {
    let args: Vec<String> = std::env::args().collect();
    let mut s = String::from("facecal");
    for a in args.iter().skip(1) {
        s.push(' ');
        s.push_str(a);
    }
    s
}

/// A report folder.
pub struct Report {
    dir: PathBuf,
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    crate::io::atomic_write(path, |w| {
        use std::io::Write;
        w.write_all(bytes).map_err(|e| Error::io(path, e))
    })
}

impl Report {
    /// Opens (creating it if needed) the report folder `dir`.
    pub fn create(dir: &Path) -> Result<Self> {
        if dir.exists() && !dir.is_dir() {
            return Err(Error::parse(
                dir,
                None,
                "exists and is not a directory; expected a folder for the report",
            ));
        }
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        Ok(Report {
            dir: dir.to_path_buf(),
        })
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes an image file (PNG bytes) into the folder, atomically.
    pub fn write_image(&self, file: &str, png: &[u8]) -> Result<PathBuf> {
        let p = self.dir.join(file);
        write_bytes(&p, png)?;
        Ok(p)
    }

    /// Adds (or replaces) a section: renders its charts, stores its JSON and rewrites
    /// index.html. Returns the path of index.html.
    pub fn add(&self, section: &Section) -> Result<PathBuf> {
        render_figures(&self.dir, section)?;
        let json = serde_json::to_vec_pretty(section)
            .map_err(|e| Error::invalid(format!("section `{}`: {e}", section.id)))?;
        write_bytes(
            &self.dir.join(format!("{}{SECTION_SUFFIX}", section.id)),
            &json,
        )?;
        self.write_index()
    }

    /// Reads every section of the folder, sorted by (order, id).
    pub fn sections(&self) -> Result<Vec<Section>> {
        let mut out = Vec::new();
        let rd = std::fs::read_dir(&self.dir).map_err(|e| Error::io(&self.dir, e))?;
        let mut paths: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.ends_with(SECTION_SUFFIX))
            })
            .collect();
        paths.sort();
        for p in paths {
            let text = crate::files::read_to_string(&p)?;
            let s: Section = crate::files::json(text.as_bytes()).map_err(|e| {
                Error::parse(&p, Some(e.line()), format!("not a report section: {e}"))
            })?;
            out.push(s);
        }
        out.sort_by(|a, b| (a.order, &a.id).cmp(&(b.order, &b.id)));
        Ok(out)
    }

    /// Re-renders every chart of every section and rewrites index.html (`facecal report`).
    /// Returns (sections, charts rendered).
    pub fn rebuild(&self) -> Result<(usize, usize)> {
        let secs = self.sections()?;
        let mut charts = 0;
        for s in &secs {
            charts += render_figures(&self.dir, s)?;
        }
        self.write_index()?;
        Ok((secs.len(), charts))
    }

    /// Writes index.html from the sections of the folder.
    pub fn write_index(&self) -> Result<PathBuf> {
        let secs = self.sections()?;
        let page = html(&secs, &self.dir);
        let p = self.dir.join("index.html");
        write_bytes(&p, page.as_bytes())?;
        Ok(p)
    }
}

fn render_figures(dir: &Path, s: &Section) -> Result<usize> {
    let mut n = 0;
    for (k, f) in s.figures.iter().enumerate() {
        check_file_name(&f.file)?;
        if s.figures[..k].iter().any(|g| g.file == f.file) {
            return Err(Error::invalid(format!(
                "report section `{}`: two figures are named `{}`; expected one file per figure",
                s.id, f.file
            )));
        }
        if let Some(c) = &f.chart {
            write_bytes(&dir.join(&f.file), &c.render_png()?)?;
            n += 1;
        }
    }
    Ok(n)
}

/// Figure files stay inside the report folder and are PNG images: never a section, the index
/// or any other file a report folder holds.
fn check_file_name(f: &str) -> Result<()> {
    if f.is_empty() || f.contains('/') || f.contains('\\') || f.starts_with('.') {
        return Err(Error::invalid(format!(
            "report figure `{f}`: expected a plain file name inside the report folder"
        )));
    }
    if !f.ends_with(".png") {
        return Err(Error::invalid(format!(
            "report figure `{f}`: expected a .png file name (a figure is a PNG image)"
        )));
    }
    Ok(())
}

/// HTML-escapes text.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            _ => o.push(ch),
        }
    }
    o
}

fn html(secs: &[Section], dir: &Path) -> String {
    let mut body = String::new();
    let mut toc = String::new();
    for s in secs {
        toc.push_str(&format!(
            "<li><a href=\"#{}\">{}</a></li>",
            esc(&s.id),
            esc(&s.title)
        ));
        body.push_str(&format!(
            "<section id=\"{}\"><h2>{}</h2><p class=\"cmd\"><code>{}</code></p>\n",
            esc(&s.id),
            esc(&s.title),
            esc(&s.command)
        ));
        if !s.key_numbers.is_empty() {
            body.push_str("<table class=\"keys\">");
            for (k, v) in &s.key_numbers {
                body.push_str(&format!("<tr><th>{}</th><td>{}</td></tr>", esc(k), esc(v)));
            }
            body.push_str("</table>\n");
        }
        for f in &s.figures {
            let missing = if dir.join(&f.file).exists() {
                ""
            } else {
                " (image missing: run `facecal report` on this folder)"
            };
            body.push_str(&format!(
                "<figure><a href=\"{0}\"><img src=\"{0}\" alt=\"{1}\"></a><figcaption>{1}{2}</figcaption></figure>\n",
                esc(&f.file),
                esc(&f.caption),
                missing
            ));
        }
        for t in &s.tables {
            body.push_str(&format!(
                "<h3>{}</h3><table class=\"data\"><tr>",
                esc(&t.title)
            ));
            for h in &t.header {
                body.push_str(&format!("<th>{}</th>", esc(h)));
            }
            body.push_str("</tr>");
            for r in &t.rows {
                body.push_str("<tr>");
                for c in r {
                    body.push_str(&format!("<td>{}</td>", esc(c)));
                }
                body.push_str("</tr>");
            }
            body.push_str("</table>\n");
        }
        body.push_str("</section>\n");
    }
    format!(
        "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>facecal report</title>\n\
<style>body{{font-family:sans-serif;margin:2em;max-width:1300px}}\
table{{border-collapse:collapse;margin:0.5em 0}}td,th{{padding:3px 10px;border-bottom:1px solid #ddd}}\
table.data td{{text-align:right}}table.data td:first-child{{text-align:left}}\
table.keys th{{text-align:left;font-weight:normal;color:#444}}\
img{{max-width:100%;border:1px solid #eee}}figure{{margin:1em 0}}figcaption{{color:#444}}\
.cmd code{{background:#f4f4f4;padding:2px 6px}}</style></head><body>\n\
<h1>facecal report</h1><ul>{toc}</ul>\n{body}\
<p>Each section's data: <code>&lt;id&gt;.section.json</code>; <code>facecal report {}</code> re-renders the charts.</p>\
</body></html>\n",
        esc(&dir.display().to_string())
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn section(id: &str, order: u32) -> Section {
        Section {
            id: id.into(),
            order,
            title: format!("T {id}"),
            command: "facecal x <y>".into(),
            key_numbers: vec![("mean".into(), "1.5".into())],
            tables: vec![Table {
                title: "t".into(),
                header: vec!["a".into(), "b".into()],
                rows: vec![vec!["x".into(), "2".into()]],
            }],
            figures: vec![Figure {
                file: format!("{id}.png"),
                caption: "bars".into(),
                chart: Some(Chart::Bars(Bars {
                    title: "errors".into(),
                    y_label: "cm".into(),
                    categories: vec!["jaw_open".into(), "brows_up".into()],
                    series: vec![
                        BarSeries {
                            name: "before".into(),
                            values: vec![1.0, 2.0],
                        },
                        BarSeries {
                            name: "after".into(),
                            values: vec![0.5, f64::NAN],
                        },
                    ],
                })),
            }],
        }
    }

    /// A section from a stranger cannot overwrite the folder's other files, and a chart of
    /// absurd size or values is an error or drawn clipped, never a panic or a hang.
    #[test]
    fn hostile_sections_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let r = Report::create(d.path()).unwrap();
        for bad in ["b.section.json", "index.html", "x.sh", "../x.png", ".x.png"] {
            let mut s = section("b", 1);
            s.figures[0].file = bad.into();
            assert!(r.add(&s).is_err(), "{bad}");
        }
        let mut s = section("b", 1);
        let f = s.figures[0].clone();
        s.figures.push(f);
        let e = r.add(&s).unwrap_err().to_string();
        assert!(e.contains("two figures are named `b.png`"), "{e}");
        let line = |y: Vec<f64>| LineSeries {
            name: "x".into(),
            y,
            color: 0,
            dashed: false,
        };
        let panel = Panel {
            title: "p".into(),
            series: vec![line(vec![1e308, -1e308, 0.0])],
        };
        let many = Chart::Curves(Curves {
            title: "c".into(),
            x_label: "frame".into(),
            panels: vec![panel.clone(); 20_000],
        });
        let e = many.render_png().unwrap_err().to_string();
        assert!(e.contains("pixels"), "{e}");
        let huge = Chart::Curves(Curves {
            title: "c".into(),
            x_label: "frame".into(),
            panels: vec![panel],
        });
        assert!(huge.render_png().is_ok());
    }

    #[test]
    fn sections_render_index_and_rebuild() {
        let d = tempfile::tempdir().unwrap();
        let r = Report::create(d.path()).unwrap();
        r.add(&section("b", 2)).unwrap();
        let idx = r.add(&section("a", 1)).unwrap();
        let page = std::fs::read_to_string(idx).unwrap();
        // Order by `order`, escaping, images present.
        assert!(page.find("T a").unwrap() < page.find("T b").unwrap());
        assert!(page.contains("facecal x &lt;y&gt;"));
        assert!(!page.contains("image missing"));
        let png = std::fs::read(d.path().join("a.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(
            img.dimensions(),
            Chart::Bars(Bars {
                title: String::new(),
                y_label: String::new(),
                categories: vec![String::new(); 2],
                series: vec![],
            })
            .size()
        );
        // The chart is not blank: it has the first series' colour.
        let c = chart::palette(0);
        assert!(img.pixels().any(|p| p.0 == [c.0, c.1, c.2]));
        std::fs::remove_file(d.path().join("a.png")).unwrap();
        let (s, n) = r.rebuild().unwrap();
        assert_eq!((s, n), (2, 2));
        assert!(d.path().join("a.png").exists());
    }

    #[test]
    fn bad_sections_are_errors() {
        let d = tempfile::tempdir().unwrap();
        let r = Report::create(d.path()).unwrap();
        let mut s = section("c", 0);
        s.figures[0].file = "../escape.png".into();
        assert!(r.add(&s).is_err());
        let mut s = section("c", 0);
        if let Some(Chart::Bars(b)) = &mut s.figures[0].chart {
            b.series[0].values.pop();
        }
        let e = r.add(&s).unwrap_err().to_string();
        assert!(e.contains("before"), "{e}");
        std::fs::write(d.path().join("x.section.json"), "{").unwrap();
        let e = r.rebuild().unwrap_err().to_string();
        assert!(e.contains("x.section.json"), "{e}");
        let f = d.path().join("file");
        std::fs::write(&f, "").unwrap();
        assert!(Report::create(&f).is_err());
    }

    #[test]
    fn paths_and_maps_render_and_check_shapes() {
        let panel = |n: usize| PathPanel {
            title: "column 1 of C".into(),
            x_label: "c_11".into(),
            y_label: "c_21".into(),
            x: (0..n).map(|i| (i as f64 * 0.1).cos()).collect(),
            y: (0..n).map(|i| (i as f64 * 0.1).sin()).collect(),
            step: (0..n).map(|i| 10.0 * i as f64).collect(),
            marks: vec![[0.0, 0.0]],
        };
        let mut p = Paths {
            title: "descent".into(),
            color_label: "step".into(),
            panels: vec![panel(40), panel(40), panel(40), panel(40)],
        };
        let c = Chart::Paths(p.clone());
        let img = image::load_from_memory(&c.render_png().unwrap())
            .unwrap()
            .to_rgb8();
        assert_eq!(img.dimensions(), c.size());
        // The first and the last step's colours are both there.
        for t in [0.0, 1.0] {
            let k = chart::colormap(t);
            assert!(img.pixels().any(|px| px.0 == k), "colour {k:?} missing");
        }
        p.panels[1].step.pop();
        let e = Chart::Paths(p).render_png().unwrap_err().to_string();
        assert!(e.contains("column 1 of C"), "{e}");

        let mut m = Maps {
            title: "L".into(),
            columns: vec!["1e-1".into(), "1e0".into(), "1e1".into()],
            x_label: "s".into(),
            y_label: "sub-iteration".into(),
            value_label: "L".into(),
            panels: vec![MapPanel {
                title: "T1".into(),
                rows: (0..20)
                    .map(|i| vec![1e-8 * (i + 1) as f64, 1e-4, 0.0])
                    .collect(),
                span: 40.0,
            }],
        };
        let c = Chart::Maps(m.clone());
        let img = image::load_from_memory(&c.render_png().unwrap())
            .unwrap()
            .to_rgb8();
        assert_eq!(img.dimensions(), c.size());
        let lo = chart::colormap(0.0);
        assert!(img.pixels().any(|px| px.0 == lo));
        m.panels[0].rows[3].push(1.0);
        let e = Chart::Maps(m).render_png().unwrap_err().to_string();
        assert!(e.contains("3 values per row"), "{e}");
    }

    #[test]
    fn curves_render() {
        let c = Chart::Curves(Curves {
            title: "controls".into(),
            x_label: "frame".into(),
            panels: (0..4)
                .map(|k| Panel {
                    title: format!("c{k}"),
                    series: vec![
                        LineSeries {
                            name: "tracked".into(),
                            y: (0..50).map(|i| (i as f64 * 0.1 + k as f64).sin()).collect(),
                            color: 0,
                            dashed: false,
                        },
                        LineSeries {
                            name: "truth".into(),
                            y: vec![0.25; 50],
                            color: 1,
                            dashed: true,
                        },
                    ],
                })
                .collect(),
        });
        let png = c.render_png().unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), c.size());
        let (a, b) = (chart::palette(0), chart::palette(1));
        assert!(img.pixels().any(|p| p.0 == [a.0, a.1, a.2]));
        assert!(img.pixels().any(|p| p.0 == [b.0, b.1, b.2]));
    }
}
