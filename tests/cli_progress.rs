//! Progress of the long commands: bars only on a terminal, plain lines with `--log info`,
//! never control characters in a pipe.

mod common;
use common::{demo_performer, facecal, p};
use std::path::Path;

/// Runs facecal with stderr piped; asserts success and returns stderr.
fn stderr_of(args: &[&str]) -> String {
    let out = facecal(args);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "facecal {args:?}: {err}");
    err
}

fn assert_plain(args: &[&str], err: &str) {
    assert!(
        !err.contains('\x1b') && !err.contains('\r'),
        "facecal {args:?} wrote control characters into a pipe: {err:?}"
    );
}

fn calibrate_args(d: &Path, out: &str) -> Vec<String> {
    [
        "calibrate",
        "--rig",
        &p(d, "demo.rig"),
        "--captures",
        &p(d, "perf/captures"),
        "--expressions",
        &p(d, "perf/expressions.toml"),
        "-o",
        &p(d, out),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

#[test]
fn long_commands_in_a_pipe_and_with_log_info() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    demo_performer(d, 4);
    let cal = calibrate_args(d, "cal.rig");
    let cal: Vec<&str> = cal.iter().map(String::as_str).collect();
    let finetune = [
        "finetune",
        "--rig",
        &p(d, "cal.rig"),
        "--captures",
        &p(d, "perf/captures"),
        "--expressions",
        &p(d, "perf/expressions.toml"),
        "--iterations",
        "1",
        "-o",
        &p(d, "ft.rig"),
    ];
    let track = [
        "track",
        "--rig",
        &p(d, "ft.rig"),
        "--frames",
        &p(d, "perf/rom.npy"),
        "--align",
        "-o",
        &p(d, "rom.csv"),
    ];
    let synth = [
        "synth",
        "performer",
        "--rig",
        &p(d, "demo.rig"),
        "--seed",
        "5",
        "-o",
        &p(d, "perf5"),
    ];
    for args in [&cal[..], &finetune[..], &track[..], &synth[..]] {
        let err = stderr_of(args);
        assert_plain(args, &err);
    }

    // --log info: the steps as plain lines (no colours in a pipe).
    let mut info = vec!["--log", "info"];
    let cal2 = calibrate_args(d, "cal2.rig");
    info.extend(cal2.iter().map(String::as_str));
    let err = stderr_of(&info);
    assert_plain(&info, &err);
    for step in [
        "calibration: aligning",
        "calibration: estimating the capture noise",
        "calibration: fitting the shapes",
    ] {
        assert!(err.contains(step), "no `{step}` line in {err}");
    }
    let mut info = vec!["--log", "info"];
    let mut ft2 = finetune.to_vec();
    let out = p(d, "ft2.rig");
    *ft2.last_mut().unwrap() = &out;
    info.extend(ft2);
    let err = stderr_of(&info);
    assert_plain(&info, &err);
    assert!(err.contains("fine-tuning: stage 1"), "{err}");
    assert!(err.contains("Simon-Says control error"), "{err}");
}

/// On a terminal (emulated by util-linux `script`) the spinner draws the library's steps.
#[test]
#[cfg_attr(
    facecal_no_script,
    ignore = "needs util-linux `script` to emulate a terminal"
)]
fn a_terminal_sees_the_steps() {
    if std::process::Command::new("script")
        .arg("--version")
        .output()
        .is_err()
    {
        eprintln!("SKIPPED a_terminal_sees_the_steps: no `script` command on this machine");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    demo_performer(d, 4);
    let cal = calibrate_args(d, "cal.rig");
    let cmd = std::iter::once(env!("CARGO_BIN_EXE_facecal").to_string())
        .chain(cal)
        .collect::<Vec<_>>()
        .join(" ");
    let tty = on_a_terminal(&cmd, &p(d, "tty.txt"));
    assert!(tty.contains("calibration: fitting the shapes"), "{tty}");
    assert!(tty.contains('\r'), "no bar redraws on the terminal: {tty}");
    // Fine-tuning shows its stage out of the stages, its step out of the budget and the time
    // left.
    let ft = [
        env!("CARGO_BIN_EXE_facecal"),
        "finetune",
        "--rig",
        &p(d, "cal.rig"),
        "--captures",
        &p(d, "perf/captures"),
        "--expressions",
        &p(d, "perf/expressions.toml"),
        "--stages",
        "1,4",
        "--iterations",
        "4",
        "-o",
        &p(d, "ft.rig"),
    ]
    .join(" ");
    let tty = on_a_terminal(&ft, &p(d, "tty_ft.txt"));
    assert!(tty.contains("stage 1 (1 of 2) · step "), "{tty}");
    assert!(tty.contains("/4 · loss") && tty.contains("left"), "{tty}");
}

/// What the command line `cmd` shows on a terminal (util-linux `script`, its log in `log`).
fn on_a_terminal(cmd: &str, log: &str) -> String {
    let out = std::process::Command::new("script")
        .args(["-qec", cmd, log])
        .output()
        .expect("run script");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&std::fs::read(log).unwrap()).into_owned()
}
