//! `facecal paper linear` from the command line: the tables with both iteration counts, the
//! report section with Figures 1-4 as valid PNGs (re-rendered by `facecal report`), and a bad
//! report folder refused before the runs start.

mod common;
use common::{facecal, ok, p};

const FIGURES: [&str; 5] = [
    "paper_linear_fig1.png",
    "paper_linear_fig2.png",
    "paper_linear_fig3.png",
    "paper_linear_fig4.png",
    "paper_linear_table4.png",
];

/// Decodes a PNG and checks it is a real picture: sensible size, not one flat colour.
fn check_png(path: &std::path::Path) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(
        &bytes[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is not a PNG",
        path.display()
    );
    let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    let (w, h) = img.dimensions();
    assert!(w >= 300 && h >= 200, "{}: {w}×{h}", path.display());
    let first = img.get_pixel(0, 0).0;
    let other = img.pixels().filter(|px| px.0 != first).count();
    assert!(
        other > (w * h / 50) as usize,
        "{} is nearly blank",
        path.display()
    );
}

#[test]
fn paper_linear_writes_tables_and_figures() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("report");
    let out = ok(&["paper", "linear", "--report", &p(tmp.path(), "report")]);
    for needle in [
        "Table 4: T2 (Eq. 28)",
        "@tol",
        "table4_without_over_with_dvhat",
        "spectral radius",
        "19 runs in",
    ] {
        assert!(out.contains(needle), "output lacks `{needle}`:\n{out}");
    }
    for f in FIGURES {
        check_png(&dir.join(f));
    }
    let page = std::fs::read_to_string(dir.join("index.html")).unwrap();
    assert!(page.contains("id=\"paper_linear\""));
    for f in FIGURES {
        assert!(page.contains(f), "index.html does not show {f}");
    }
    // The section's JSON holds the chart data: `facecal report` draws the figures again.
    for f in FIGURES {
        std::fs::remove_file(dir.join(f)).unwrap();
    }
    ok(&["report", &p(tmp.path(), "report")]);
    for f in FIGURES {
        check_png(&dir.join(f));
    }
}

#[test]
fn a_bad_report_folder_is_refused_at_once() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("not_a_dir");
    std::fs::write(&file, "x").unwrap();
    let t0 = std::time::Instant::now();
    let out = facecal(&["paper", "linear", "--report", file.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("not_a_dir") && err.contains("not a directory"),
        "{err}"
    );
    assert!(t0.elapsed().as_secs_f64() < 5.0, "the runs started first");
}
