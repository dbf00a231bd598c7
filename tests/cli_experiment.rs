//! `facecal experiment` from the command line: a small sweep prints its table, writes every
//! cell (`-o`), a report section with its charts (`--report`) and `--json`; bad options are
//! clear errors.

mod common;
use common::{facecal, ok, p};

#[test]
fn a_small_sweep_writes_its_table_cells_and_report() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let out = ok(&[
        "experiment",
        "--rigs",
        "demo",
        "--seeds",
        "4",
        "--noise",
        "0,0.02",
        "--iterations",
        "2",
        "-o",
        &p(d, "cells.json"),
        "--report",
        &p(d, "report"),
    ]);
    for needle in [
        "fitted",
        "calibrated",
        "fine-tuned",
        "true",
        "oracle",
        "cal/fit",
        "2 trials",
    ] {
        assert!(out.contains(needle), "output lacks `{needle}`:\n{out}");
    }
    let cells: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("cells.json")).unwrap()).unwrap();
    let rows = cells["summary"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(cells["cells"].as_array().unwrap().len(), 2);
    for row in rows {
        let ratio = row["mae_ratio_to_fitted"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x[0] == "calibrated")
            .unwrap()[1]
            .as_f64()
            .unwrap();
        assert!(
            ratio < 1.0,
            "calibrated / fitted = {ratio} at noise {}",
            row["noise_level"]
        );
        // The worst take is a ratio of one seed's take, at least the mean ratio's smallest
        // take; fine-tuning's share of the gap and its no-worse count are there.
        let worst = row["worst_take_ratio"].as_f64().unwrap();
        assert!(worst.is_finite() && worst > 0.0 && worst < 1.5, "{row}");
        let (no_worse, pairs) = (
            row["finetune_no_worse"][0].as_u64().unwrap(),
            row["finetune_no_worse"][1].as_u64().unwrap(),
        );
        assert_eq!(pairs, 3, "one seed × three takes: {row}");
        assert!(no_worse <= pairs);
        assert!(row.get("gap_closed").is_some(), "{row}");
    }
    // Every take of the trial is scored, the single controls included.
    let takes: Vec<&str> = cells["cells"][0]["trial"]["scores"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["rig"] == "fitted")
        .map(|s| s["take"].as_str().unwrap())
        .collect();
    assert_eq!(takes, ["rom", "speech", "singles"]);
    let page = std::fs::read_to_string(d.join("report/index.html")).unwrap();
    assert!(page.contains("id=\"experiment\""));
    for f in [
        "experiment_mae_noise_0.png",
        "experiment_mae_noise_0.02.png",
        "experiment_ratio_to_fitted.png",
    ] {
        assert!(d.join("report").join(f).is_file(), "{f} missing");
    }
    // --json prints the summary only.
    let j = ok(&[
        "experiment",
        "--rigs",
        "demo",
        "--seeds",
        "4",
        "--noise",
        "0.02",
        "--no-finetune",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&j).unwrap();
    assert_eq!(v.as_array().unwrap().len(), 1);
    assert!(v[0]["control_mae"]
        .as_array()
        .unwrap()
        .iter()
        .all(|x| x[0] != "fine-tuned"));
}

#[test]
fn bad_options_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    for (args, needle) in [
        (vec!["--seeds", "5-1"], "--seeds 5-1"),
        (vec!["--seeds", "x"], "--seeds x"),
        (vec!["--noise=-0.1"], "--noise -0.1"),
        (vec!["--noise", "2"], "--noise 2"),
        (vec!["--iterations", "0"], "--iterations 0"),
        (vec!["--rigs", "no/such.rig"], "no/such.rig"),
        (
            vec!["--rigs", "ict", "--ict-dir", "no/such/dir"],
            "no/such/dir",
        ),
    ] {
        let mut a = vec!["experiment", "--no-finetune"];
        a.extend(args.iter());
        let out = facecal(&a);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{a:?} succeeded");
        assert!(err.contains(needle), "{a:?}: {err}");
        assert!(!err.contains("panicked"), "{a:?}: {err}");
    }
    let _ = tmp;
}
