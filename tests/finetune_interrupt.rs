//! Ctrl-C during `facecal finetune` (issue 8): SIGINT leaves the best θ_T so far in
//! `<output>.checkpoint` and exits with status 130; `--resume` continues from it.
#![cfg(unix)]

use facecal::io::RigFile;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

mod common;
use common::{demo_performer, facecal, ok, p};

#[test]
fn sigint_checkpoints_and_resume_finishes() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let set = demo_performer(d, 3);
    ok(&[
        "calibrate",
        "--rig",
        &p(d, "demo.rig"),
        "--captures",
        &p(d, "perf/captures"),
        "--expressions",
        &set,
        "-o",
        &p(d, "cal.rig"),
    ]);
    // Stage 1 is short, stage 2 practically endless: the signal is sent once the stage-1
    // checkpoint is announced, so it always lands inside stage 2 (no timing guesses).
    std::fs::write(
        d.join("long.toml"),
        "[stage1]\ngamma1 = 1e4\ngamma2 = 1.0\ngamma_eps = 1e-2\niters = 2\n\
         [stage23]\ngamma1 = 1e3\ngamma2 = 0.1\ngamma_eps = 1e-3\niters = 100000000\n",
    )
    .unwrap();
    let base = [
        "finetune",
        "--rig",
        &p(d, "cal.rig"),
        "--captures",
        &p(d, "perf/captures"),
        "--expressions",
        &set,
        "-o",
        &p(d, "track.rig"),
        "--stages",
        "1,2",
    ];
    let ck = d.join("track.rig.checkpoint");
    // --resume without a checkpoint: a clear error.
    let mut args = base.to_vec();
    args.push("--resume");
    let out = facecal(&args);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && e.contains("checkpoint"), "{e}");

    let mut args = base.to_vec();
    let cfg = p(d, "long.toml");
    args.extend(["--config", &cfg]);
    let mut child = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(&args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start facecal finetune");
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut log = String::new();
    loop {
        let mut line = String::new();
        let n = stderr.read_line(&mut line).unwrap();
        assert!(n > 0, "finetune ended before its first checkpoint:\n{log}");
        log.push_str(&line);
        if line.contains("checkpoint written") {
            break;
        }
    }
    // The stage-1 checkpoint is a valid tracking rig.
    let first = RigFile::load(&ck).expect("stage-1 checkpoint");
    assert_eq!(
        first.meta.extra["checkpoint"]["completed_stages"],
        serde_json::json!([1])
    );
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut stderr, &mut rest).unwrap();
    log.push_str(&rest);
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "exit status {status:?}:\n{log}");
    assert!(
        log.contains("interrupted in stage 2") && log.contains("--resume"),
        "{log}"
    );
    assert!(!d.join("track.rig").exists(), "no output on interruption");
    // The checkpoint: a loadable rig file with θ_T and the progress; no temporary left.
    let file = RigFile::load(&ck).expect("checkpoint after SIGINT");
    let theta_t = file.theta_tracking.as_ref().expect("θ_T");
    assert!(theta_t.iter().all(|x| x.is_finite()));
    let info = &file.meta.extra["checkpoint"];
    assert_eq!(info["interrupted"], true, "{info}");
    assert_eq!(info["stage"], 2, "{info}");
    assert_eq!(info["completed_stages"], serde_json::json!([1]), "{info}");
    let leftovers: Vec<_> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // Resume with another expression set: refused, the checkpoint untouched.
    let before = std::fs::read(&ck).unwrap();
    let mut args = base.to_vec();
    let other = p(d, "other.toml");
    std::fs::write(
        &other,
        std::fs::read_to_string(&set).unwrap() + "\n# edited\n",
    )
    .unwrap();
    let k = args.iter().position(|x| *x == "--expressions").unwrap();
    args[k + 1] = &other;
    args.push("--resume");
    let out = facecal(&args);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("another expression set"),
        "{e}"
    );
    assert_eq!(std::fs::read(&ck).unwrap(), before);
    // Resume with other fine-tuning options: refused naming each field that differs, the
    // checkpoint untouched (step budgets may differ: below).
    let lr = p(d, "lr.toml");
    std::fs::write(&lr, "lr = 0.02\n").unwrap();
    for (extra, field) in [
        (vec!["--config", &lr], "lr (checkpoint 0.01, this run 0.02)"),
        (vec!["--dvhat", "exact-inverse"], "dvhat"),
        (vec!["--stages", "1,2,3"], "stages"),
    ] {
        let mut args = base.to_vec();
        if extra[0] == "--stages" {
            args.truncate(args.len() - 2);
        }
        args.extend(extra);
        args.push("--resume");
        let out = facecal(&args);
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && e.contains("other fine-tuning options") && e.contains(field),
            "{e}"
        );
        assert_eq!(std::fs::read(&ck).unwrap(), before);
    }
    // Resume: stage 1 is skipped, stage 2 starts from the checkpoint θ_T and finishes.
    let mut args = base.to_vec();
    args.extend(["--resume", "--iterations", "2", "--json"]);
    let j: serde_json::Value = serde_json::from_str(&ok(&args)).unwrap();
    assert_eq!(j["resumed_stages"], serde_json::json!([1]));
    let stages: Vec<u64> = j["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["stage"].as_u64().unwrap())
        .collect();
    assert_eq!(stages, vec![2]);
    let done = RigFile::load(&d.join("track.rig")).expect("resumed output");
    let tt = done.theta_tracking.expect("θ_T");
    assert_eq!(tt.len(), theta_t.len());
    assert!(tt.iter().all(|x| x.is_finite()));
    assert!(!ck.exists(), "the finished rig supersedes the checkpoint");
    // The finished tracking rig tracks.
    ok(&[
        "track",
        "--rig",
        &p(d, "track.rig"),
        "--frames",
        &p(d, "perf/speech.npy"),
        "-o",
        &p(d, "speech.csv"),
    ]);
}
