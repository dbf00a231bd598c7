//! The bad-input matrix: every command that reads a kind of input, run through the binary on
//! each way that input can be wrong (missing, empty, truncated, wrong vertex count, NaN/Inf,
//! unknown control, out-of-range mask index, duplicate names, topology mismatch, unwritable
//! output, a crashing / hanging / garbage-speaking external tracker).
//!
//! One table, one checker ([`check`]): each case must
//! 1. exit non-zero,
//! 2. name the file or field in its message,
//! 3. not panic,
//! 4. leave no output behind (the output path does not exist; the output folder, fresh and
//!    empty before the run, is still empty: no stray temporary files),
//! 5. leave its inputs unchanged (hashes before and after).

use facecal::io::npy::{read_array, write_npy_f64};
use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const BLACKBOX: &str = env!("CARGO_BIN_EXE_facecal-blackbox-tracker");

/// Fixtures shared by every case (read-only inputs; each case writes into its own folder).
struct Fx {
    dir: PathBuf,
}

impl Fx {
    fn p(&self, rel: &str) -> String {
        self.dir.join(rel).to_str().unwrap().to_string()
    }
    fn write(&self, rel: &str, bytes: impl AsRef<[u8]>) {
        let p = self.dir.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }
    fn read(&self, rel: &str) -> Vec<u8> {
        std::fs::read(self.dir.join(rel)).unwrap()
    }
    /// A copy of the captures folder (symlinks) with `file` replaced by `bytes`.
    fn captures_with(&self, name: &str, file: &str, bytes: &[u8]) {
        let src = self.dir.join("perf/captures");
        let dst = self.dir.join(name);
        std::fs::create_dir_all(&dst).unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let e = e.unwrap();
            if e.file_name() != file {
                std::os::unix::fs::symlink(e.path(), dst.join(e.file_name())).unwrap();
            }
        }
        std::fs::write(dst.join(file), bytes).unwrap();
    }
}

/// `track` on frames with a NaN / an Inf: exit 0, the frame named in the summary, every output
/// row finite (the bad frame replaced by its neighbours' average, never poisoning them).
#[test]
fn track_reports_and_skips_non_finite_frames() {
    let fx = fixtures();
    let rig = fx.p("demo.rig");
    for (file, frame) in [("nan.npy", 1), ("inf.npy", 0)] {
        let out = tempfile::tempdir().unwrap();
        let csv = out.path().join("c.csv");
        let o = Command::new(env!("CARGO_BIN_EXE_facecal"))
            .args(["track", "--rig", &rig, "--frames", &fx.p(file), "-o"])
            .arg(&csv)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(o.status.success(), "{file}: {text}");
        assert!(text.contains(&format!("frame {frame}")), "{file}: {text}");
        let table = std::fs::read_to_string(&csv).unwrap();
        let rows: Vec<&str> = table.lines().skip(1).collect();
        assert_eq!(rows.len(), 3, "{file}");
        for r in rows {
            for v in r.split(',').skip(1) {
                let x: f64 = v.parse().unwrap();
                assert!(x.is_finite(), "{file}: {r}");
            }
        }
    }
}

/// An expression set of thousands of expressions: `synth performer` refuses before it makes
/// any geometry (it filled memory), naming the size and the limit.
#[test]
fn huge_expression_sets_are_refused_before_the_work() {
    let fx = fixtures();
    let mut set =
        String::from("name = \"huge\"\n\n[[expression]]\nname = \"neutral\"\ncontrols = []\n");
    for k in 0..3000 {
        set.push_str(&format!(
            "\n[[expression]]\nname = \"jaw_{k}\"\ncontrols = {{ jawOpen = {} }}\n",
            0.1 + 0.9 * k as f64 / 3000.0
        ));
    }
    fx.write("huge_set.toml", set);
    let out = tempfile::tempdir().unwrap();
    let start = std::time::Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args([
            "synth",
            "performer",
            "--seed",
            "1",
            "--rig",
            &fx.p("demo.rig"),
            "--expressions",
        ])
        .arg(fx.p("huge_set.toml"))
        .arg("-o")
        .arg(out.path().join("p"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("3001 expressions") && err.contains("the limit is 4 GB"),
        "{err}"
    );
    assert!(!out.path().join("p").exists());
    assert!(start.elapsed().as_secs() < 60, "{:?}", start.elapsed());
}

/// Results that would be wrong without a word: each run succeeds and says what is off.
#[test]
fn doubtful_runs_say_so() {
    let fx = fixtures();
    let rig = fx.p("demo.rig");
    let (rom3, caps) = (fx.p("rom3.npy"), fx.p("perf/captures"));
    let set = fx.p("perf/expressions.toml");
    let out = tempfile::tempdir().unwrap();
    let o = |f: &str| out.path().join(f).to_str().unwrap().to_string();
    std::fs::copy(
        fx.dir.join("resume/t.rig.checkpoint"),
        o("t.rig.checkpoint"),
    )
    .unwrap();
    let ck_rig = o("theta_t.rig");
    std::fs::copy(fx.dir.join("resume/t.rig.checkpoint"), &ck_rig).unwrap();
    let (c_csv, cal, t_rig) = (o("c.csv"), o("cal.rig"), o("t.rig"));
    let runs: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (
            vec![
                "track",
                "--rig",
                &rig,
                "--frames",
                &rom3,
                "-o",
                &c_csv,
                "--tracker",
                "bounded?l1=1e9",
            ],
            vec!["every control is 0 in every one of the 3 frames", "l1"],
        ),
        (
            vec![
                "calibrate",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &set,
                "-o",
                &cal,
                "--noise",
                "1e9",
            ],
            vec![
                "--noise 1000000000 is",
                "× the capture noise",
                "estimated from the captures",
            ],
        ),
        (
            vec![
                "finetune",
                "--rig",
                &ck_rig,
                "--captures",
                &caps,
                "--expressions",
                &set,
                "-o",
                &t_rig,
                "--stages",
                "1",
                "--iterations",
                "1",
            ],
            vec![
                "already holds a fine-tuned tracking rig θ_T",
                "holds the checkpoint of an earlier, unfinished run",
            ],
        ),
    ];
    for (args, needles) in runs {
        let r = Command::new(env!("CARGO_BIN_EXE_facecal"))
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(r.status.success(), "{args:?}: {err}");
        for n in needles {
            assert!(err.contains(n), "{args:?}: stderr lacks `{n}`: {err}");
        }
    }
}

fn run_ok(args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn fixtures() -> &'static Fx {
    static FX: OnceLock<Fx> = OnceLock::new();
    FX.get_or_init(|| {
        // Under the target folder, replaced on every run (no temporary folder leaks).
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("bad_input");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let fx = Fx { dir };
        run_ok(&["rig", "demo", "-o", &fx.p("demo.rig")]);
        run_ok(&[
            "synth",
            "performer",
            "--rig",
            &fx.p("demo.rig"),
            "--seed",
            "1",
            "-o",
            &fx.p("perf"),
        ]);
        // Small inputs: 3 frames of the range of motion, 3 rows of its truth.
        let rom = read_array(&fx.dir.join("perf/rom.npy"), None).unwrap();
        let (nv, m) = (rom.shape[1], rom.shape[1] * 3);
        write_npy_f64(&fx.dir.join("rom3.npy"), &[3, nv, 3], &rom.data[..3 * m]).unwrap();
        let truth = String::from_utf8(fx.read("perf/rom_truth.csv")).unwrap();
        let ctl: Vec<&str> = truth.lines().take(4).collect();
        fx.write("ctl.csv", ctl.join("\n") + "\n");
        let header = ctl[0];
        let ncol = header.split(',').count();
        let row = |v: &str| {
            std::iter::once("0")
                .chain(std::iter::repeat_n(v, ncol - 1))
                .collect::<Vec<_>>()
                .join(",")
        };
        for big in ["perf/rom.npy", "perf/speech.npy"] {
            std::fs::remove_file(fx.dir.join(big)).unwrap();
        }
        // Bad frames.
        let mut nan = rom.data[..3 * m].to_vec();
        nan[m + 7] = f64::NAN;
        write_npy_f64(&fx.dir.join("nan.npy"), &[3, nv, 3], &nan).unwrap();
        let mut inf = rom.data[..3 * m].to_vec();
        inf[5] = f64::INFINITY;
        write_npy_f64(&fx.dir.join("inf.npy"), &[3, nv, 3], &inf).unwrap();
        let short: Vec<f64> = (0..3)
            .flat_map(|f| rom.data[f * m..f * m + m - 3].to_vec())
            .collect();
        write_npy_f64(&fx.dir.join("wrongv.npy"), &[3, nv - 1, 3], &short).unwrap();
        let full = fx.read("rom3.npy");
        fx.write("truncated.npy", &full[..full.len() / 2]);
        // A header that declares 2 of the 3 frames the file holds.
        let head_end = 10 + u16::from_le_bytes([full[8], full[9]]) as usize;
        let npy_header = String::from_utf8(full[10..head_end].to_vec()).unwrap();
        let fewer = npy_header.replace("(3, ", "(2, ");
        assert_ne!(npy_header, fewer);
        fx.write(
            "extra.npy",
            [&full[..10], fewer.as_bytes(), &full[head_end..]].concat(),
        );
        fx.write("empty.npy", b"");
        fx.write("empty.csv", b"");
        fx.write("empty.json", b"");
        fx.write("empty.rig", b"");
        fx.write("empty.obj", b"");
        fx.write("empty.toml", b"");
        fx.write("neg_lr.toml", b"lr = -1.0\n");
        fx.write("typo.toml", b"[stage1]\ngama1 = 3.0\n");
        fx.write("bad_floor.toml", b"[prior]\nmagnitude_floor = 0.0\n");
        // Expression sets naming a mask file beside them, and one outside their folder.
        let masked = |mask: &str| {
            format!("name = \"m\"\n\n[[expression]]\nname = \"neutral\"\ncontrols = []\n\n[[expression]]\nname = \"jaw_open\"\ncontrols = [\"jawOpen\"]\nmask = \"{mask}\"\n")
        };
        fx.write("ex/victim.toml", masked("victim.txt"));
        fx.write("ex/victim.txt", "1 2 3\n");
        fx.write("ex/outside.toml", masked("../afile"));
        for (name, stages) in [
            ("stages5", "[5]"),
            ("stages_empty", "[]"),
            ("stages_repeat", "[1, 1, 1]"),
            ("stages_order", "[4, 1]"),
        ] {
            fx.write(&format!("{name}.toml"), format!("stages = {stages}\n"));
        }
        fx.write("garbage.rig", b"this is not a rig file at all\n");
        let rig = fx.read("demo.rig");
        fx.write("truncated.rig", &rig[..rig.len() * 2 / 3]);
        fx.write("nan.rig", nan_rig(&rig));
        // Frames of float16, with no frame, with a finite but absurd coordinate.
        let f16_header = format!("{{'descr': '<f2', 'fortran_order': False, 'shape': (3, {nv}, 3), }}");
        let pad = 64 - (10 + f16_header.len() + 1) % 64;
        let mut f16 = b"\x93NUMPY\x01\x00".to_vec();
        f16.extend(((f16_header.len() + pad + 1) as u16).to_le_bytes());
        f16.extend(f16_header.as_bytes());
        f16.extend(std::iter::repeat_n(b' ', pad));
        f16.push(b'\n');
        f16.extend(std::iter::repeat_n(0u8, 2 * 3 * m));
        fx.write("f16.npy", f16);
        write_npy_f64(&fx.dir.join("zero.npy"), &[0, nv, 3], &[]).unwrap();
        let mut huge = rom.data[..3 * m].to_vec();
        huge[m + 4] = 1e300;
        write_npy_f64(&fx.dir.join("huge.npy"), &[3, nv, 3], &huge).unwrap();
        // Bad control tables.
        fx.write("ctl_nan.csv", format!("{header}\n{}\n", row("NaN")));
        fx.write("ctl_inf.csv", format!("{header}\n{}\n", row("inf")));
        // The frames of ctl.csv plus a column that names no control.
        let unknown: Vec<String> = ctl
            .iter()
            .enumerate()
            .map(|(k, l)| format!("{l},{}", if k == 0 { "notAControl" } else { "0.5" }))
            .collect();
        fx.write("ctl_unknown.csv", unknown.join("\n") + "\n");
        fx.write("ctl_dup.csv", "frame,jawOpen,jawOpen\n0,0.5,0.5\n");
        // The frames of ctl.csv renumbered 100, 101, … and with one frame number twice.
        let shifted: Vec<String> = ctl
            .iter()
            .enumerate()
            .map(|(k, l)| {
                if k == 0 {
                    l.to_string()
                } else {
                    let (_, rest) = l.split_once(',').unwrap();
                    format!("{},{rest}", 99 + k)
                }
            })
            .collect();
        fx.write("ctl_shifted.csv", shifted.join("\n") + "\n");
        let twice: Vec<String> = ctl
            .iter()
            .enumerate()
            .map(|(k, l)| {
                if k == 2 {
                    let (_, rest) = l.split_once(',').unwrap();
                    format!("0,{rest}")
                } else {
                    l.to_string()
                }
            })
            .collect();
        fx.write("ctl_twice.csv", twice.join("\n") + "\n");
        fx.write("ctl_truncated.csv", format!("{header}\n0,0.5"));
        fx.write("ctl_text.csv", "frame,jawOpen\n0,abc\n");
        fx.write(
            "ctl_unknown.json",
            r#"{"controls": ["notAControl"], "frames": [[0.5], [0.5], [0.5]]}"#,
        );
        fx.write(
            "ctl_dup.json",
            r#"{"controls": ["jawOpen", "jawOpen"], "frames": [[0.5, 0.5]]}"#,
        );
        fx.write("ctl_truncated.json", r#"{"controls": ["jawOpen"], "fra"#);
        fx.write(
            "ctl_key_twice.json",
            r#"{"controls": ["jawOpen"], "frames": [[0.5]], "frames": [[0.9]]}"#,
        );
        for (name, fps) in [("ctl_fps_tiny.json", "1e-300"), ("ctl_fps_huge.json", "1e308")] {
            fx.write(
                name,
                format!(r#"{{"controls": ["jawOpen"], "frames": [[0.5], [0.2]], "fps": {fps}}}"#),
            );
        }
        // Bad expression sets.
        let set = String::from_utf8(fx.read("perf/expressions.toml")).unwrap();
        fx.write("set_truncated.toml", &set[..set.len() / 3]);
        fx.write(
            "set_unknown.toml",
            "[[expression]]\nname = \"neutral\"\ncontrols = {}\n[[expression]]\nname = \"jaw_open\"\ncontrols = { notAControl = 1.0 }\n",
        );
        fx.write(
            "set_dup.toml",
            "[[expression]]\nname = \"jaw_open\"\ncontrols = { jawOpen = 1.0 }\n[[expression]]\nname = \"jaw_open\"\ncontrols = { jawOpen = 0.5 }\n",
        );
        fx.write(
            "set_nan.toml",
            "[[expression]]\nname = \"jaw_open\"\ncontrols = { jawOpen = nan }\n",
        );
        fx.write("mask_oob.txt", "1 2 3\n99999999\n");
        fx.write(
            "set_mask.toml",
            "[[expression]]\nname = \"neutral\"\ncontrols = {}\n[[expression]]\nname = \"jaw_open\"\ncontrols = { jawOpen = 1.0 }\nmask = \"mask_oob.txt\"\n",
        );
        fx.write(
            "set_region.toml",
            "[[expression]]\nname = \"neutral\"\ncontrols = {}\n[[expression]]\nname = \"jaw_open\"\ncontrols = { jawOpen = 1.0 }\nmask = \"no_such_region\"\n",
        );
        // Bad captures (one file of the folder replaced).
        let jaw = fx.read("perf/captures/jaw_open.obj");
        let jaw_text = String::from_utf8(jaw.clone()).unwrap();
        fx.captures_with("caps_empty", "jaw_open.obj", b"");
        fx.captures_with("caps_truncated", "jaw_open.obj", &jaw[..jaw.len() / 2]);
        let first_v = jaw_text.find("\nv ").unwrap() + 1;
        let line_end = first_v + jaw_text[first_v..].find('\n').unwrap();
        let mut nan_obj = jaw_text.clone();
        nan_obj.replace_range(first_v..line_end, "v nan 0 0");
        fx.captures_with("caps_nan", "jaw_open.obj", nan_obj.as_bytes());
        let mut huge_obj = jaw_text.clone();
        huge_obj.replace_range(first_v..line_end, "v 1e300 0 0");
        fx.captures_with("caps_huge", "jaw_open.obj", huge_obj.as_bytes());
        fx.captures_with("caps_both", "jaw_open.npy", b"");
        write_npy_f64(
            &fx.dir.join("caps_both/jaw_open.npy"),
            &[nv, 3],
            &rom.data[..m],
        )
        .unwrap();
        fx.write(
            "set_bounds.toml",
            "[[expression]]\nname = \"neutral\"\ncontrols = {}\n[[expression]]\nname = \"jaw_open\"\ncontrols = { jawOpen = 7.5 }\n",
        );
        let mut fewer = jaw_text.clone();
        fewer.replace_range(first_v..line_end + 1, "");
        let fewer: String = fewer
            .lines()
            .filter(|l| !l.starts_with("f "))
            .map(|l| format!("{l}\n"))
            .collect();
        fx.captures_with("caps_wrongv", "jaw_open.obj", fewer.as_bytes());
        // Degenerate captures: jaw_open collapsed to one point; jaw_open a copy of the
        // neutral; an .npz archive holding jaw_open twice.
        let zero: String = jaw_text
            .lines()
            .map(|l| if l.starts_with("v ") { "v 0 0 0" } else { l })
            .map(|l| format!("{l}\n"))
            .collect();
        fx.captures_with("caps_zero", "jaw_open.obj", zero.as_bytes());
        fx.captures_with("caps_same", "jaw_open.obj", &fx.read("perf/captures/neutral.obj"));
        fx.captures_with("caps_copy", "jaw_left.obj", &fx.read("perf/captures/jaw_open.obj"));
        let mut arrays: Vec<(String, Vec<f64>)> = Vec::new();
        let mut names: Vec<_> = std::fs::read_dir(fx.dir.join("perf/captures"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        names.sort();
        for p in names {
            let stem = p.file_stem().unwrap().to_str().unwrap().to_string();
            arrays.push((stem, facecal::io::read_mesh(&p).unwrap().positions));
        }
        let jaw_again = arrays.iter().find(|a| a.0 == "jaw_open").unwrap().clone();
        arrays.push(jaw_again);
        let shape = [nv, 3];
        let views: Vec<(&str, &[usize], &[f64])> = arrays
            .iter()
            .map(|(n, d)| (n.as_str(), &shape[..], d.as_slice()))
            .collect();
        facecal::io::npy::write_npz_f64(&fx.dir.join("caps_dup.npz"), &views).unwrap();
        // Rig files with a NaN UV, an absurd θ entry, an absurd neutral vertex.
        fx.write("nan_uv.rig", patch_tensor(&rig, "uvs", 7, &f32::NAN.to_le_bytes()));
        fx.write("huge_theta.rig", patch_tensor(&rig, "theta", 11, &3e299f64.to_le_bytes()));
        fx.write("huge_neutral.rig", patch_tensor(&rig, "neutral", 4, &1e300f64.to_le_bytes()));
        // OBJ rig folders with a NaN UV and a UV beyond f32; a GLB with a NaN TEXCOORD_0.
        const QUAD_UV: &str = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n";
        fx.write("nanuv/neutral.obj", QUAD_UV.replace("vt 1 1", "vt nan 1"));
        fx.write("nanuv/jawOpen.obj", QUAD_UV.replace("v 1 1 0", "v 1 1 1"));
        fx.write("hugeuv/neutral.obj", QUAD_UV.replace("vt 1 1", "vt 1e300 1"));
        fx.write("hugeuv/jawOpen.obj", QUAD_UV.replace("v 1 1 0", "v 1 1 1"));
        fx.write("nan_uv.glb", nan_uv_glb());
        // A finetune checkpoint written with another learning rate (for --resume).
        let mut ck = facecal::io::RigFile::load(&fx.dir.join("demo.rig")).unwrap();
        ck.theta_tracking = Some(facecal::rig::RigExt::params(ck.rig.as_rig()).to_vec());
        let mut settings = facecal::finetune::FinetuneOptions::for_framework(facecal::rig::Framework::Blendshape);
        settings.lr = 0.5;
        ck.meta.extra = serde_json::json!({
            "tracker": "bounded",
            "settings": serde_json::to_value(&settings).unwrap(),
            "checkpoint": {"completed_stages": [1], "stage": null, "iteration": 0, "interrupted": false},
        });
        std::fs::create_dir_all(fx.dir.join("resume")).unwrap();
        ck.save(&fx.dir.join("resume/t.rig.checkpoint")).unwrap();
        // An OBJ rig folder whose shape has another face list than the neutral; one with a
        // shape of a different vertex count; one with a NaN.
        const QUAD: &str = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n";
        fx.write("topo/neutral.obj", QUAD);
        fx.write(
            "topo/jawOpen.obj",
            "v 0 0 0\nv 1 0 0\nv 1 1 1\nv 0 1 0\nf 1 2 3\nf 1 3 4\n",
        );
        // A shape whose file name (so its control's name) holds a newline.
        fx.write("ctlname/neutral.obj", QUAD);
        fx.write("ctlname/jaw\nOpen.obj", "v 0 0 0\nv 1 0 0\nv 1 1 1\nv 0 1 0\nf 1 2 3 4\n");
        fx.write("vcount/neutral.obj", QUAD);
        fx.write("vcount/jawOpen.obj", "v 0 0 0\nv 1 0 0\nv 1 1 1\nf 1 2 3\n");
        fx.write("nanobj/neutral.obj", QUAD);
        fx.write(
            "nanobj/jawOpen.obj",
            "v 0 0 0\nv 1 0 0\nv 1 inf 1\nv 0 1 0\nf 1 2 3 4\n",
        );
        fx.write("okobj/neutral.obj", QUAD);
        fx.write("okobj/jawOpen.obj", "v 0 0 0\nv 1 0 0\nv 1 1 1\nv 0 1 0\nf 1 2 3 4\n");
        // glTF assets (JSON only: these fail before any buffer is read).
        let mesh = r#""meshes":[{"name":"Wolf3D_Head","primitives":[{"attributes":{"POSITION":0},"targets":[{"POSITION":0}]}]}]"#;
        fx.write(
            "draco.gltf",
            format!(r#"{{"asset":{{"version":"2.0"}},"extensionsUsed":["KHR_draco_mesh_compression"],"extensionsRequired":["KHR_draco_mesh_compression"],{mesh}}}"#),
        );
        fx.write("head.gltf", format!(r#"{{"asset":{{"version":"2.0"}},{mesh}}}"#));
        // glTF assets whose buffer names a file outside the asset's folder, a device, or
        // declares fewer bytes than its views use; a GLB whose length field lies.
        let tri = |buffer: &str| {
            format!(
                r#"{{"asset":{{"version":"2.0"}},"buffers":[{buffer}],"bufferViews":[{{"buffer":0,"byteLength":36}}],"accessors":[{{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}}],"meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"targets":[{{"POSITION":0}}]}}]}}],"nodes":[{{"mesh":0}}]}}"#
            )
        };
        fx.write("escape/abs.gltf", tri(r#"{"byteLength":36,"uri":"/etc/passwd"}"#));
        fx.write(
            "escape/up.gltf",
            tri(r#"{"byteLength":36,"uri":"../../../../../../../../etc/passwd"}"#),
        );
        fx.write("escape/zero.gltf", tri(r#"{"byteLength":72,"uri":"/dev/zero"}"#));
        std::os::unix::fs::symlink("/dev/zero", fx.dir.join("escape/zero.bin")).unwrap();
        fx.write("escape/zerolink.gltf", tri(r#"{"byteLength":72,"uri":"zero.bin"}"#));
        fx.write(
            "escape/short.gltf",
            tri(r#"{"byteLength":12,"uri":"data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAA"}"#),
        );
        let mut lying = nan_uv_glb();
        lying[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        fx.write("escape/lying.glb", lying);
        // A captures folder whose expression links to /dev/zero.
        std::fs::create_dir_all(fx.dir.join("caps_dev")).unwrap();
        for e in std::fs::read_dir(fx.dir.join("perf/captures")).unwrap() {
            let e = e.unwrap();
            let to = fx.dir.join("caps_dev").join(e.file_name());
            if e.file_name() == "jaw_open.obj" {
                std::os::unix::fs::symlink("/dev/zero", to).unwrap();
            } else {
                std::os::unix::fs::symlink(e.path(), to).unwrap();
            }
        }
        fx.write("emptyobj/neutral.obj", QUAD);
        fx.write("emptyobj/jawOpen.obj", "");
        // Frames as an OBJ folder with another topology than the rig.
        fx.write("topo_frames/f0.obj", QUAD);
        // A regular file where an output folder's parent should be.
        fx.write("afile", "x");
        fx
    })
}

/// Rig file bytes with element `index` of tensor `name` overwritten by `value` (its bytes).
fn patch_tensor(bytes: &[u8], name: &str, index: usize, value: &[u8]) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let start = 8 + n + header[name]["data_offsets"][0].as_u64().unwrap() as usize;
    let at = start + index * value.len();
    let mut out = bytes.to_vec();
    out[at..at + value.len()].copy_from_slice(value);
    out
}

/// A GLB of one triangle whose TEXCOORD_0 holds a NaN.
fn nan_uv_glb() -> Vec<u8> {
    let mut bin: Vec<u8> = Vec::new();
    for x in [0f32, 0., 0., 1., 0., 0., 0., 1., 0.] {
        bin.extend(x.to_le_bytes());
    }
    for x in [0f32, 0., 1., 0., f32::NAN, 1.] {
        bin.extend(x.to_le_bytes());
    }
    let json = format!(
        r#"{{"asset":{{"version":"2.0"}},"buffers":[{{"byteLength":{}}}],"bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":36}},{{"buffer":0,"byteOffset":36,"byteLength":24}}],"accessors":[{{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}},{{"bufferView":1,"componentType":5126,"count":3,"type":"VEC2"}}],"meshes":[{{"primitives":[{{"attributes":{{"POSITION":0,"TEXCOORD_0":1}},"targets":[{{"POSITION":0}}]}}]}}],"nodes":[{{"mesh":0}}],"scenes":[{{"nodes":[0]}}],"scene":0}}"#,
        bin.len()
    );
    let mut j = json.into_bytes();
    while j.len() % 4 != 0 {
        j.push(b' ');
    }
    let total = 12 + 8 + j.len() + 8 + bin.len();
    let mut out = b"glTF".to_vec();
    out.extend(2u32.to_le_bytes());
    out.extend((total as u32).to_le_bytes());
    out.extend((j.len() as u32).to_le_bytes());
    out.extend(b"JSON");
    out.extend(j);
    out.extend((bin.len() as u32).to_le_bytes());
    out.extend(b"BIN\0");
    out.extend(bin);
    out
}

/// The demo rig file with one value of its first f64 tensor set to NaN.
fn nan_rig(bytes: &[u8]) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let (_, t) = header
        .as_object()
        .unwrap()
        .iter()
        .find(|(k, v)| *k != "__metadata__" && v["dtype"] == "F64")
        .expect("an f64 tensor");
    let start = 8 + n + t["data_offsets"][0].as_u64().unwrap() as usize;
    let mut out = bytes.to_vec();
    out[start + 8..start + 16].copy_from_slice(&f64::NAN.to_le_bytes());
    out
}

/// One row of the matrix.
struct Case {
    name: String,
    /// Arguments; `{out}` is replaced by the case's (fresh, empty) output folder.
    args: Vec<String>,
    /// Files or folders that must be unchanged.
    inputs: Vec<String>,
    /// Output path (relative to the output folder) that must not exist afterwards.
    output: String,
    /// Every one must appear in stderr (a file name, a field, a control).
    needles: Vec<String>,
}

fn case(name: &str, args: &[&str], inputs: &[&str], output: &str, needles: &[&str]) -> Case {
    Case {
        name: name.into(),
        args: args.iter().map(|s| s.to_string()).collect(),
        inputs: inputs.iter().map(|s| s.to_string()).collect(),
        output: output.into(),
        needles: needles.iter().map(|s| s.to_string()).collect(),
    }
}

fn strs(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| s.to_string()).collect()
}

fn hash_path(p: &Path, h: &mut DefaultHasher) {
    if p.is_dir() {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(p)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        entries.sort();
        for e in entries {
            e.file_name().hash(h);
            hash_path(&e, h);
        }
    } else if p.is_file() {
        std::fs::read(p).unwrap().hash(h);
    } else if let Ok(target) = std::fs::read_link(p) {
        // A link to a device (e.g. /dev/zero): its target, never its endless content.
        target.hash(h);
    } else {
        "missing".hash(h);
    }
}

fn hash_of(p: &str) -> u64 {
    let mut h = DefaultHasher::new();
    hash_path(Path::new(p), &mut h);
    h.finish()
}

/// Runs one case and returns what is wrong with it (empty: all five properties hold).
fn check(c: &Case) -> Vec<String> {
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().to_str().unwrap();
    let args: Vec<String> = c.args.iter().map(|a| a.replace("{out}", out)).collect();
    let before: Vec<u64> = c.inputs.iter().map(|p| hash_of(p)).collect();
    let o = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(&args)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    let mut bad = Vec::new();
    if o.status.success() {
        bad.push("exited 0".to_string());
    }
    if err.contains("panicked") {
        bad.push("panicked".into());
    }
    for n in &c.needles {
        if !err.contains(n.as_str()) {
            bad.push(format!("stderr does not mention `{n}`"));
        }
    }
    if !c.output.is_empty() && out_dir.path().join(&c.output).exists() {
        bad.push(format!("left the output `{}`", c.output));
    }
    let left: Vec<_> = std::fs::read_dir(out_dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    if !left.is_empty() {
        bad.push(format!("left files in the output folder: {left:?}"));
    }
    for (p, h) in c.inputs.iter().zip(before) {
        if hash_of(p) != h {
            bad.push(format!("changed the input `{p}`"));
        }
    }
    if !bad.is_empty() {
        bad.insert(0, format!("stderr: {}", err.trim()));
    }
    bad
}

/// Runs every case (a few at a time) and fails listing every case that broke a property.
fn run_matrix(cases: Vec<Case>) {
    let n = cases.len();
    let results: Vec<(String, Vec<String>)> = std::thread::scope(|s| {
        let chunks: Vec<&[Case]> = cases.chunks(n.div_ceil(3).max(1)).collect();
        let handles: Vec<_> = chunks
            .into_iter()
            .map(|ch| {
                s.spawn(move || {
                    ch.iter()
                        .map(|c| (c.name.clone(), check(c)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap())
            .collect()
    });
    let failed: Vec<String> = results
        .iter()
        .filter(|(_, b)| !b.is_empty())
        .map(|(name, b)| format!("{name}:\n    {}", b.join("\n    ")))
        .collect();
    assert!(
        failed.is_empty(),
        "{} of {n} bad-input cases broke a property:\n{}",
        failed.len(),
        failed.join("\n")
    );
}

/// Bad rig files × every command that reads a rig.
#[test]
fn bad_rig_files() {
    let fx = fixtures();
    let (rom3, ctl, caps) = (fx.p("rom3.npy"), fx.p("ctl.csv"), fx.p("perf/captures"));
    let set = fx.p("perf/expressions.toml");
    let (demo, neutral) = (fx.p("demo.rig"), fx.p("perf/captures/neutral.obj"));
    let mut cases = Vec::new();
    let bad = [
        ("missing", "missing.rig", vec!["missing.rig"]),
        ("empty", "empty.rig", vec!["empty.rig", "empty"]),
        ("truncated", "truncated.rig", vec!["truncated.rig"]),
        ("garbage", "garbage.rig", vec!["garbage.rig"]),
        ("nan", "nan.rig", vec!["nan.rig", "finite"]),
        ("NaN UV", "nan_uv.rig", vec!["nan_uv.rig", "UV 3", "uvs"]),
        (
            "absurd θ",
            "huge_theta.rig",
            vec!["huge_theta.rig", "θ[11]", "3e299", "rig's size"],
        ),
        (
            "absurd neutral",
            "huge_neutral.rig",
            vec!["huge_neutral.rig", "vertex 1", "1e300"],
        ),
    ];
    for (kind, file, needles) in &bad {
        let rig = fx.p(file);
        let needles: Vec<&str> = needles.to_vec();
        let r = rig.as_str();
        let table: Vec<(&str, Vec<&str>, &str)> = vec![
            ("rig info", vec!["rig", "info", r], ""),
            (
                "rig eval",
                vec!["rig", "eval", r, "--controls", &ctl, "-o", "{out}/v.npy"],
                "v.npy",
            ),
            (
                "rig export",
                vec!["rig", "export", r, "-o", "{out}/r.glb"],
                "r.glb",
            ),
            (
                "calibrate",
                vec![
                    "calibrate",
                    "--rig",
                    r,
                    "--captures",
                    &caps,
                    "--expressions",
                    &set,
                    "-o",
                    "{out}/cal.rig",
                ],
                "cal.rig",
            ),
            (
                "finetune",
                vec![
                    "finetune",
                    "--rig",
                    r,
                    "--captures",
                    &caps,
                    "--expressions",
                    &set,
                    "-o",
                    "{out}/t.rig",
                    "--iterations",
                    "1",
                ],
                "t.rig",
            ),
            (
                "track",
                vec!["track", "--rig", r, "--frames", &rom3, "-o", "{out}/c.csv"],
                "c.csv",
            ),
            (
                "eval",
                vec![
                    "eval",
                    "--controls",
                    &ctl,
                    "--truth",
                    &ctl,
                    "--rig",
                    r,
                    "--frames",
                    &rom3,
                ],
                "",
            ),
            (
                "retarget",
                vec![
                    "retarget",
                    "--controls",
                    &ctl,
                    "--rig",
                    r,
                    "-o",
                    "{out}/a.glb",
                ],
                "a.glb",
            ),
            (
                "retarget --source-rig",
                vec![
                    "retarget",
                    "--controls",
                    &ctl,
                    "--rig",
                    &demo,
                    "--source-rig",
                    r,
                    "-o",
                    "{out}/a.glb",
                ],
                "a.glb",
            ),
            (
                "synth performer",
                vec![
                    "synth",
                    "performer",
                    "--rig",
                    r,
                    "--seed",
                    "1",
                    "-o",
                    "{out}/p",
                ],
                "p",
            ),
            (
                "rig fit",
                vec![
                    "rig",
                    "fit",
                    "--rig",
                    r,
                    "--neutral",
                    &neutral,
                    "-o",
                    "{out}/f.rig",
                ],
                "f.rig",
            ),
        ];
        for (cmd, args, output) in table {
            cases.push(case(
                &format!("{cmd}: {kind} rig"),
                &args,
                &[r, &ctl, &rom3],
                output,
                &needles,
            ));
        }
    }
    run_matrix(cases);
}

/// Bad geometry: frames (.npy, OBJ folders), captures, OBJ rig folders, neutrals.
#[test]
fn bad_geometry() {
    let fx = fixtures();
    let rig = fx.p("demo.rig");
    let set = fx.p("perf/expressions.toml");
    let ctl = fx.p("ctl.csv");
    let mut cases = Vec::new();
    let frames = [
        ("missing", "missing.npy", vec!["missing.npy"]),
        ("empty", "empty.npy", vec!["empty.npy"]),
        ("truncated", "truncated.npy", vec!["truncated.npy"]),
        (
            "more data than its header declares",
            "extra.npy",
            vec![
                "extra.npy",
                "header declares the shape [2,",
                "does not describe the data",
            ],
        ),
        ("NaN", "nan.npy", vec!["nan.npy", "finite"]),
        ("Inf", "inf.npy", vec!["inf.npy", "finite"]),
        (
            "wrong vertex count",
            "wrongv.npy",
            vec!["wrongv.npy", "8180"],
        ),
        ("topology mismatch", "topo_frames", vec!["f0.obj", "4"]),
        (
            "float16",
            "f16.npy",
            vec!["f16.npy", "<f2", "float32 or float64"],
        ),
        ("no frame", "zero.npy", vec!["zero.npy", "0"]),
    ];
    for (kind, file, needles) in &frames {
        let f = fx.p(file);
        // `track` reports and skips non-finite frames instead (issue 5): see
        // `track_reports_and_skips_non_finite_frames`.
        if !matches!(*kind, "NaN" | "Inf") {
            cases.push(case(
                &format!("track: {kind} frames"),
                &["track", "--rig", &rig, "--frames", &f, "-o", "{out}/c.csv"],
                &[&rig, &f],
                "c.csv",
                needles,
            ));
        }
        cases.push(case(
            &format!("eval --frames: {kind} frames"),
            &[
                "eval",
                "--controls",
                &ctl,
                "--truth",
                &ctl,
                "--rig",
                &rig,
                "--frames",
                &f,
            ],
            &[&rig, &f, &ctl],
            "",
            needles,
        ));
    }
    let captures = [
        ("missing", "caps_missing", vec!["caps_missing"]),
        ("empty", "caps_empty", vec!["jaw_open.obj", "empty"]),
        ("truncated", "caps_truncated", vec!["jaw_open.obj"]),
        ("NaN", "caps_nan", vec!["jaw_open.obj", "finite"]),
        (
            "an expression linked to /dev/zero",
            "caps_dev",
            vec!["jaw_open.obj", "not a regular file"],
        ),
        (
            "absurd coordinate",
            "caps_huge",
            vec!["jaw_open.obj", "1e300", "rig's size"],
        ),
        (
            "two captures for one expression",
            "caps_both",
            vec!["jaw_open.obj", "jaw_open.npy", "two captures"],
        ),
        (
            "wrong vertex count",
            "caps_wrongv",
            vec!["jaw_open.obj", "8180"],
        ),
        (
            "collapsed",
            "caps_zero",
            vec!["jaw_open.obj", "capture `jaw_open`", "collapsed"],
        ),
        (
            "neutral copied as an expression",
            "caps_same",
            vec![
                "jaw_open.obj",
                "identical to the neutral",
                "neutral.obj",
                "jawOpen",
            ],
        ),
        (
            "one expression's capture copied as another's",
            "caps_copy",
            vec![
                "jaw_left.obj",
                "capture `jaw_left` is identical to capture `jaw_open`",
            ],
        ),
        (
            "npz with a key twice",
            "caps_dup.npz",
            vec!["caps_dup.npz", "`jaw_open` twice"],
        ),
    ];
    for (kind, dir, needles) in &captures {
        let d = fx.p(dir);
        cases.push(case(
            &format!("calibrate: {kind} capture"),
            &[
                "calibrate",
                "--rig",
                &rig,
                "--captures",
                &d,
                "--expressions",
                &set,
                "-o",
                "{out}/cal.rig",
            ],
            &[&rig, &d],
            "cal.rig",
            needles,
        ));
        cases.push(case(
            &format!("finetune: {kind} capture"),
            &[
                "finetune",
                "--rig",
                &rig,
                "--captures",
                &d,
                "--expressions",
                &set,
                "-o",
                "{out}/t.rig",
                "--iterations",
                "1",
            ],
            &[&rig, &d],
            "t.rig",
            needles,
        ));
    }
    let huge = fx.p("huge.npy");
    cases.push(case(
        "track: a finite but absurd coordinate",
        &[
            "track",
            "--rig",
            &rig,
            "--frames",
            &huge,
            "-o",
            "{out}/c.csv",
        ],
        &[&rig, &huge],
        "c.csv",
        &["huge.npy", "frame 1", "1e300"],
    ));
    let bounds = fx.p("set_bounds.toml");
    let caps = fx.p("perf/captures");
    let resume = fx.p("resume");
    let resumed_out = fx.p("resume/t.rig");
    cases.push(case(
        "finetune --resume: a checkpoint written with other options",
        &[
            "finetune",
            "--rig",
            &rig,
            "--captures",
            &caps,
            "--expressions",
            &set,
            "-o",
            &resumed_out,
            "--resume",
            "--iterations",
            "1",
        ],
        &[&rig, &caps, &resume],
        "",
        &["t.rig.checkpoint", "lr (checkpoint 0.5, this run 0.01)"],
    ));
    cases.push(case(
        "calibrate: an expression strength outside the control's bounds",
        &[
            "calibrate",
            "--rig",
            &rig,
            "--captures",
            &caps,
            "--expressions",
            &bounds,
            "-o",
            "{out}/cal.rig",
        ],
        &[&rig, &caps, &bounds],
        "cal.rig",
        &["set_bounds.toml", "jaw_open", "jawOpen", "7.5", "bounds"],
    ));
    let folders = [
        ("topology mismatch", "topo", vec!["jawOpen.obj", "face"]),
        ("wrong vertex count", "vcount", vec!["jawOpen.obj", "3"]),
        ("Inf", "nanobj", vec!["jawOpen.obj", "finite"]),
        ("empty shape", "emptyobj", vec!["jawOpen.obj", "empty"]),
        (
            "a control name with a newline",
            "ctlname",
            vec!["ctlname", "control character '\\n'"],
        ),
        ("missing", "no_such_folder", vec!["no_such_folder"]),
        (
            "NaN UV",
            "nanuv",
            vec!["neutral.obj", "texture u", "finite"],
        ),
        (
            "UV beyond f32",
            "hugeuv",
            vec!["neutral.obj", "1e300", "f32"],
        ),
        (
            "NaN UV (GLB)",
            "nan_uv.glb",
            vec!["nan_uv.glb", "TEXCOORD_0", "finite"],
        ),
    ];
    for (kind, dir, needles) in &folders {
        let d = fx.p(dir);
        cases.push(case(
            &format!("rig import: {kind}"),
            &["rig", "import", &d, "-o", "{out}/r.rig"],
            &[&d],
            "r.rig",
            needles,
        ));
    }
    let gltf_cases = [
        (
            "a required geometry extension facecal cannot decode",
            vec!["draco.gltf"],
            vec![
                "draco.gltf",
                "extensionsRequired[0]",
                "KHR_draco_mesh_compression",
            ],
        ),
        (
            "--mesh naming no mesh",
            vec!["head.gltf", "--mesh", "EyeLeft"],
            vec!["head.gltf", "--mesh EyeLeft", "Wolf3D_Head"],
        ),
        (
            "--units not a length unit",
            vec!["okobj", "--units", "furlong"],
            vec!["--units furlong", "`m`, `cm` or `mm`"],
        ),
        (
            "a buffer uri that is absolute",
            vec!["escape/abs.gltf"],
            vec!["abs.gltf", "buffers[0].uri", "/etc/passwd", "is absolute"],
        ),
        (
            "a buffer uri that climbs out of the asset's folder",
            vec!["escape/up.gltf"],
            vec!["up.gltf", "buffers[0].uri", "leaves the file's folder"],
        ),
        (
            "a buffer uri naming /dev/zero",
            vec!["escape/zero.gltf"],
            vec!["zero.gltf", "buffers[0].uri", "is absolute"],
        ),
        (
            "a buffer uri linking to /dev/zero",
            vec!["escape/zerolink.gltf"],
            vec!["zerolink.gltf", "zero.bin", "through a link"],
        ),
        (
            "a buffer byteLength smaller than its view",
            vec!["escape/short.gltf"],
            vec!["short.gltf", "bufferViews[0]", "outside buffer 0"],
        ),
        (
            "a GLB length field beyond the file",
            vec!["escape/lying.glb"],
            vec!["lying.glb", "declares a length of 4294967295"],
        ),
    ];
    for (kind, args, needles) in &gltf_cases {
        let src = fx.p(args[0]);
        let mut a = vec!["rig", "import", src.as_str()];
        a.extend(&args[1..]);
        a.extend(["-o", "{out}/r.rig"]);
        cases.push(case(
            &format!("rig import: {kind}"),
            &a,
            &[&src],
            "r.rig",
            needles,
        ));
    }
    let neutrals = [
        ("missing", "missing.obj", vec!["missing.obj"]),
        ("empty", "empty.obj", vec!["empty.obj"]),
        (
            "truncated",
            "caps_truncated/jaw_open.obj",
            vec!["jaw_open.obj"],
        ),
        (
            "NaN",
            "caps_nan/jaw_open.obj",
            vec!["jaw_open.obj", "finite"],
        ),
        (
            "wrong vertex count",
            "caps_wrongv/jaw_open.obj",
            vec!["jaw_open.obj", "8180"],
        ),
        (
            "collapsed",
            "caps_zero/jaw_open.obj",
            vec!["jaw_open.obj", "collapsed"],
        ),
        (
            "absurd coordinate",
            "caps_huge/jaw_open.obj",
            vec!["jaw_open.obj", "1e300", "rig's size"],
        ),
    ];
    for (kind, file, needles) in &neutrals {
        let f = fx.p(file);
        cases.push(case(
            &format!("rig fit: {kind} neutral"),
            &[
                "rig",
                "fit",
                "--rig",
                &rig,
                "--neutral",
                &f,
                "-o",
                "{out}/f.rig",
            ],
            &[&rig, &f],
            "f.rig",
            needles,
        ));
        cases.push(case(
            &format!("synth performer: {kind} identity"),
            &[
                "synth",
                "performer",
                "--rig",
                &rig,
                "--identity",
                &f,
                "--seed",
                "1",
                "-o",
                "{out}/p",
            ],
            &[&rig, &f],
            "p",
            needles,
        ));
    }
    run_matrix(cases);
}

/// Bad control tables × rig eval, eval, retarget.
#[test]
fn bad_control_tables() {
    let fx = fixtures();
    let rig = fx.p("demo.rig");
    let ctl = fx.p("ctl.csv");
    let mut cases = Vec::new();
    let tables = [
        ("missing", "missing.csv", vec!["missing.csv"]),
        ("empty CSV", "empty.csv", vec!["empty.csv", "empty"]),
        ("empty JSON", "empty.json", vec!["empty.json"]),
        (
            "truncated CSV",
            "ctl_truncated.csv",
            vec!["ctl_truncated.csv"],
        ),
        (
            "truncated JSON",
            "ctl_truncated.json",
            vec!["ctl_truncated.json"],
        ),
        ("NaN", "ctl_nan.csv", vec!["ctl_nan.csv", "finite"]),
        ("Inf", "ctl_inf.csv", vec!["ctl_inf.csv", "finite"]),
        ("text", "ctl_text.csv", vec!["ctl_text.csv", "abc"]),
        (
            "unknown control",
            "ctl_unknown.csv",
            vec!["ctl_unknown.csv", "notAControl"],
        ),
        (
            "unknown control JSON",
            "ctl_unknown.json",
            vec!["ctl_unknown.json", "notAControl"],
        ),
        (
            "duplicate names",
            "ctl_dup.csv",
            vec!["ctl_dup.csv", "jawOpen"],
        ),
        (
            "duplicate names JSON",
            "ctl_dup.json",
            vec!["ctl_dup.json", "jawOpen"],
        ),
        (
            "a tiny fps",
            "ctl_fps_tiny.json",
            vec!["ctl_fps_tiny.json", "\"fps\" is 1e-300", "0.001 to 10000"],
        ),
        (
            "a huge fps",
            "ctl_fps_huge.json",
            vec!["ctl_fps_huge.json", "\"fps\" is 1e308"],
        ),
        (
            "a key given twice",
            "ctl_key_twice.json",
            vec!["ctl_key_twice.json", "`frames` is given twice"],
        ),
    ];
    for (kind, file, needles) in &tables {
        let t = fx.p(file);
        cases.push(case(
            &format!("rig eval: {kind}"),
            &["rig", "eval", &rig, "--controls", &t, "-o", "{out}/v.npy"],
            &[&rig, &t],
            "v.npy",
            needles,
        ));
        cases.push(case(
            &format!("eval --controls: {kind}"),
            &["eval", "--controls", &t, "--truth", &ctl],
            &[&rig, &t, &ctl],
            "",
            needles,
        ));
        cases.push(case(
            &format!("eval --truth: {kind}"),
            &["eval", "--controls", &ctl, "--truth", &t],
            &[&t, &ctl],
            "",
            needles,
        ));
        cases.push(case(
            &format!("retarget: {kind}"),
            &[
                "retarget",
                "--controls",
                &t,
                "--rig",
                &rig,
                "-o",
                "{out}/a.glb",
            ],
            &[&rig, &t],
            "a.glb",
            needles,
        ));
        cases.push(case(
            &format!("rig export --animation: {kind}"),
            &[
                "rig",
                "export",
                &rig,
                "--animation",
                &t,
                "-o",
                "{out}/a.glb",
            ],
            &[&rig, &t],
            "a.glb",
            needles,
        ));
    }
    for fps in ["1e-300", "1e308", "0"] {
        cases.push(case(
            &format!("retarget: --fps {fps}"),
            &[
                "retarget",
                "--controls",
                &ctl,
                "--rig",
                &rig,
                "-o",
                "{out}/a.glb",
                "--fps",
                fps,
            ],
            &[&rig, &ctl],
            "a.glb",
            &["--fps", "expected a frame rate from 0.001 to 10000"],
        ));
        cases.push(case(
            &format!("rig export: --fps {fps}"),
            &[
                "rig",
                "export",
                &rig,
                "--animation",
                &ctl,
                "-o",
                "{out}/a.glb",
                "--fps",
                fps,
            ],
            &[&rig, &ctl],
            "a.glb",
            &["--fps", "expected a frame rate"],
        ));
    }
    // eval matches rows by frame number: frames in only one table, a frame number twice.
    let (shifted, twice) = (fx.p("ctl_shifted.csv"), fx.p("ctl_twice.csv"));
    cases.push(case(
        "eval: frames in only one of the tables",
        &["eval", "--controls", &ctl, "--truth", &shifted],
        &[&ctl, &shifted],
        "",
        &[
            "ctl.csv",
            "ctl_shifted.csv",
            "frames only in",
            "100, 101, 102",
        ],
    ));
    cases.push(case(
        "eval: a frame number twice",
        &["eval", "--controls", &twice, "--truth", &ctl],
        &[&ctl, &twice],
        "",
        &["ctl_twice.csv", "frame 0 appears twice"],
    ));
    for command in [
        vec![
            "retarget",
            "--controls",
            &twice,
            "--rig",
            &rig,
            "-o",
            "{out}/a.glb",
        ],
        vec![
            "rig",
            "eval",
            &rig,
            "--controls",
            &twice,
            "-o",
            "{out}/a.glb",
        ],
    ] {
        cases.push(case(
            &format!("{}: a frame number twice", command[0]),
            &command,
            &[&rig, &twice],
            "a.glb",
            &["ctl_twice.csv", "frame 0 appears twice (first on line"],
        ));
    }
    fx.write(
        "banana.toml",
        "source_framework = \"banana\"\n[map]\njawOpen = \"jawOpen\"\n",
    );
    let banana = fx.p("banana.toml");
    cases.push(case(
        "retarget: a map whose source_framework is not a framework",
        &[
            "retarget",
            "--controls",
            &ctl,
            "--rig",
            &rig,
            "--map",
            &banana,
            "-o",
            "{out}/a.glb",
        ],
        &[&rig, &ctl, &banana],
        "a.glb",
        &[
            "banana.toml:1",
            "`source_framework` = \"banana\"",
            "blendshape, linear",
        ],
    ));
    run_matrix(cases);
}

/// Bad expression sets × calibrate, finetune, synth performer.
#[test]
fn bad_expression_sets() {
    let fx = fixtures();
    let rig = fx.p("demo.rig");
    let caps = fx.p("perf/captures");
    let mut cases = Vec::new();
    let sets = [
        ("missing", "missing.toml", vec!["missing.toml"]),
        ("empty", "empty.toml", vec!["empty.toml"]),
        (
            "truncated",
            "set_truncated.toml",
            vec!["set_truncated.toml"],
        ),
        (
            "unknown control",
            "set_unknown.toml",
            vec!["set_unknown.toml", "notAControl"],
        ),
        (
            "duplicate names",
            "set_dup.toml",
            vec!["set_dup.toml", "jaw_open"],
        ),
        ("NaN value", "set_nan.toml", vec!["set_nan.toml", "jawOpen"]),
        (
            "mask index out of range",
            "set_mask.toml",
            vec!["mask_oob.txt", "99999999"],
        ),
        (
            "unknown region",
            "set_region.toml",
            vec!["set_region.toml", "no_such_region"],
        ),
    ];
    for (kind, file, needles) in &sets {
        let s = fx.p(file);
        let ins = [rig.as_str(), s.as_str(), caps.as_str()];
        cases.push(case(
            &format!("calibrate: {kind} set"),
            &[
                "calibrate",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &s,
                "-o",
                "{out}/cal.rig",
            ],
            &ins,
            "cal.rig",
            needles,
        ));
        cases.push(case(
            &format!("finetune: {kind} set"),
            &[
                "finetune",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &s,
                "-o",
                "{out}/t.rig",
                "--iterations",
                "1",
            ],
            &ins,
            "t.rig",
            needles,
        ));
        cases.push(case(
            &format!("synth performer: {kind} set"),
            &[
                "synth",
                "performer",
                "--rig",
                &rig,
                "--expressions",
                &s,
                "--seed",
                "1",
                "-o",
                "{out}/p",
            ],
            &ins,
            "p",
            needles,
        ));
    }
    run_matrix(cases);
}

/// Outputs that cannot be written: a missing folder, a folder under a regular file, an output
/// that is an input. Nothing is created and the inputs stay as they were.
#[test]
fn unwritable_outputs() {
    let fx = fixtures();
    let rig = fx.p("demo.rig");
    let (rom3, ctl, caps) = (fx.p("rom3.npy"), fx.p("ctl.csv"), fx.p("perf/captures"));
    let set = fx.p("perf/expressions.toml");
    let mut cases = Vec::new();
    let places = [
        ("missing folder", "{out}/no/such/dir".to_string(), "no"),
        ("under a file", format!("{}/x", fx.p("afile")), ""),
        // A folder that takes no new files, even for root (a read-only place).
        ("folder that takes no new files", "/proc".to_string(), ""),
    ];
    for (kind, dir, output) in &places {
        let o = |f: &str| format!("{dir}/{f}");
        let table: Vec<(&str, Vec<String>)> = vec![
            (
                "rig demo",
                vec!["rig".into(), "demo".into(), "-o".into(), o("d.rig")],
            ),
            (
                "rig import",
                vec![
                    "rig".into(),
                    "import".into(),
                    fx.p("okobj"),
                    "-o".into(),
                    o("r.rig"),
                ],
            ),
            (
                "rig eval",
                vec![
                    "rig".into(),
                    "eval".into(),
                    rig.clone(),
                    "--controls".into(),
                    ctl.clone(),
                    "-o".into(),
                    o("v.npy"),
                ],
            ),
            (
                "rig export",
                vec![
                    "rig".into(),
                    "export".into(),
                    rig.clone(),
                    "-o".into(),
                    o("r.glb"),
                ],
            ),
            (
                "calibrate",
                vec![
                    "calibrate".into(),
                    "--rig".into(),
                    rig.clone(),
                    "--captures".into(),
                    caps.clone(),
                    "--expressions".into(),
                    set.clone(),
                    "-o".into(),
                    o("cal.rig"),
                ],
            ),
            (
                "finetune",
                vec![
                    "finetune".into(),
                    "--rig".into(),
                    rig.clone(),
                    "--captures".into(),
                    caps.clone(),
                    "--expressions".into(),
                    set.clone(),
                    "-o".into(),
                    o("t.rig"),
                    "--iterations".into(),
                    "1".into(),
                ],
            ),
            (
                "track",
                vec![
                    "track".into(),
                    "--rig".into(),
                    rig.clone(),
                    "--frames".into(),
                    rom3.clone(),
                    "-o".into(),
                    o("c.csv"),
                ],
            ),
            (
                "retarget",
                vec![
                    "retarget".into(),
                    "--controls".into(),
                    ctl.clone(),
                    "--rig".into(),
                    rig.clone(),
                    "-o".into(),
                    o("a.glb"),
                ],
            ),
            (
                "synth performer",
                vec![
                    "synth".into(),
                    "performer".into(),
                    "--rig".into(),
                    rig.clone(),
                    "--seed".into(),
                    "1".into(),
                    "-o".into(),
                    o("p"),
                ],
            ),
        ];
        for (cmd, args) in table {
            let file = args[args.iter().position(|a| a == "-o").unwrap() + 1].clone();
            let file = file.rsplit('/').next().unwrap().to_string();
            let args: Vec<&str> = args.iter().map(String::as_str).collect();
            cases.push(case(
                &format!("{cmd}: output in a {kind}"),
                &args,
                &[&rig, &fx.p("afile")],
                output,
                &[&file],
            ));
        }
    }
    // -o is fine but another output cannot be written: refused before any work, -o never
    // written; an -o of an unknown format likewise.
    let secondary = [
        (
            "track: --report in a folder that takes no new files",
            vec![
                "track",
                "--rig",
                &rig,
                "--frames",
                &rom3,
                "-o",
                "{out}/c.csv",
                "--report",
                "/proc/facecal-report",
            ],
            vec!["/proc", "does not take new files"],
        ),
        (
            "track: --glb in a folder that takes no new files",
            vec![
                "track",
                "--rig",
                &rig,
                "--frames",
                &rom3,
                "-o",
                "{out}/c.csv",
                "--glb",
                "/proc/a.glb",
            ],
            vec!["/proc/a.glb", "does not take new files"],
        ),
        (
            "track: a smoothness weight that overflows",
            vec![
                "track",
                "--rig",
                &rig,
                "--frames",
                &rom3,
                "-o",
                "{out}/c.csv",
                "--align",
                "--smooth",
                "1e308",
            ],
            vec!["smoothness weight 1e308", "from 0 to 1e6"],
        ),
        (
            "synth performer: a noise beyond the rig's size",
            vec![
                "synth",
                "performer",
                "--rig",
                &rig,
                "--seed",
                "1",
                "--noise",
                "1.7e308",
                "-o",
                "{out}/c.csv",
            ],
            vec!["--noise 1.7e308", "more than the rig's size"],
        ),
        (
            "track: -o of an unknown format",
            vec![
                "track",
                "--rig",
                &rig,
                "--frames",
                &rom3,
                "-o",
                "{out}/c.txt",
            ],
            vec!["c.txt", "unknown output format `.txt`", ".csv, .json, .npy"],
        ),
        (
            "finetune: --report in a folder that takes no new files",
            vec![
                "finetune",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &set,
                "-o",
                "{out}/c.rig",
                "--report",
                "/proc/facecal-report",
                "--iterations",
                "1",
            ],
            vec!["/proc", "does not take new files"],
        ),
    ];
    for (name, args, needles) in &secondary {
        cases.push(case(name, args, &[&rig, &rom3, &caps], "c.csv", needles));
    }
    cases.push(case(
        "report: a folder without sections (left as it was)",
        &["report", "{out}"],
        &[],
        "index.html",
        &["holds no report section"],
    ));
    // The output is an input.
    let self_out = [
        (
            "track",
            vec!["track", "--rig", &rig, "--frames", &rom3, "-o", &rom3],
        ),
        (
            "retarget",
            vec!["retarget", "--controls", &ctl, "--rig", &rig, "-o", &ctl],
        ),
        (
            "calibrate",
            vec![
                "calibrate",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &set,
                "-o",
                &rig,
            ],
        ),
        (
            "rig eval",
            vec!["rig", "eval", &rig, "--controls", &ctl, "-o", &ctl],
        ),
    ];
    for (cmd, args) in self_out {
        cases.push(case(
            &format!("{cmd}: output is an input"),
            &args,
            &[&rig, &rom3, &ctl],
            "",
            &["input"],
        ));
    }
    // One rule for every output: files inside input folders, --expressions, --config, the
    // other outputs, the checkpoint, a report folder that is a file (refused before -o is
    // written), an input inside an output folder.
    let neutral = fx.p("perf/captures/neutral.obj");
    let new_in_caps = format!("{caps}/new.rig");
    let cfg = fx.p("empty.toml");
    let afile = fx.p("afile");
    let okobj = fx.p("okobj");
    let okobj_out = format!("{okobj}/r.rig");
    let calib = |o: &str| -> Vec<String> {
        [
            "calibrate",
            "--rig",
            &rig,
            "--captures",
            &caps,
            "--expressions",
            &set,
            "-o",
            o,
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    // `command` with `--config FILE` (a fixture) and a fresh output.
    let with_config = |command: &str, file: &str| -> Vec<String> {
        let cfg = fx.p(file);
        let out = fx.p("cfg_out.rig");
        [
            command,
            "--rig",
            &rig,
            "--captures",
            &caps,
            "--expressions",
            &set,
            "--config",
            &cfg,
            "-o",
            &out,
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let mut clash: Vec<(&str, Vec<String>, Vec<&str>)> = vec![
        (
            "calibrate: -o is a capture inside the captures folder",
            calib(&neutral),
            vec!["neutral.obj", "--captures"],
        ),
        (
            "calibrate: -o is a new file inside the captures folder",
            calib(&new_in_caps),
            vec!["new.rig", "inside the input folder"],
        ),
        (
            "calibrate: -o is the expression set",
            calib(&set),
            vec!["expressions.toml", "--expressions"],
        ),
        (
            "calibrate: --report is a regular file",
            [
                calib("{out}/cal.rig"),
                vec!["--report".into(), afile.clone()],
            ]
            .concat(),
            vec!["afile", "not a directory"],
        ),
        (
            "track: -o and --npy are the same file",
            strs(&[
                "track",
                "--rig",
                &rig,
                "--frames",
                &rom3,
                "-o",
                "{out}/c.csv",
                "--npy",
                "{out}/c.csv",
            ]),
            vec!["c.csv", "--npy", "-o"],
        ),
        (
            "track: --glb is the rig",
            strs(&[
                "track",
                "--rig",
                &rig,
                "--frames",
                &rom3,
                "-o",
                "{out}/c.csv",
                "--glb",
                &rig,
            ]),
            vec!["demo.rig", "--glb", "--rig"],
        ),
        (
            "track: --report is a regular file",
            strs(&[
                "track",
                "--rig",
                &rig,
                "--frames",
                &rom3,
                "-o",
                "{out}/c.csv",
                "--report",
                &afile,
            ]),
            vec!["afile"],
        ),
        (
            "finetune: -o inside the captures folder",
            strs(&[
                "finetune",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &set,
                "-o",
                &new_in_caps,
                "--iterations",
                "1",
            ]),
            vec!["new.rig", "--captures"],
        ),
        (
            "finetune: -o is the --config file",
            strs(&[
                "finetune",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &set,
                "--config",
                &cfg,
                "-o",
                &cfg,
            ]),
            vec!["empty.toml", "--config"],
        ),
        (
            "calibrate: -o is a mask file of --expressions",
            strs(&[
                "calibrate",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &fx.p("ex/victim.toml"),
                "-o",
                &fx.p("ex/victim.txt"),
            ]),
            vec!["victim.txt", "a mask file of --expressions"],
        ),
        (
            "finetune: -o is a mask file of --expressions",
            strs(&[
                "finetune",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &fx.p("ex/victim.toml"),
                "-o",
                &fx.p("ex/victim.txt"),
            ]),
            vec!["victim.txt", "a mask file of --expressions"],
        ),
        (
            "calibrate: -o is not a .rig",
            strs(&[
                "calibrate",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &set,
                "-o",
                &fx.p("cal.txt"),
            ]),
            vec!["cal.txt", "unknown output format `.txt`; expected .rig"],
        ),
        (
            "calibrate: a mask file outside the set's folder",
            strs(&[
                "calibrate",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &fx.p("ex/outside.toml"),
                "-o",
                &fx.p("out_mask.rig"),
            ]),
            vec!["outside.toml:", "mask `../afile` leaves the file's folder"],
        ),
        (
            "calibrate: --config with a zero magnitude floor",
            with_config("calibrate", "bad_floor.toml"),
            vec!["`prior.magnitude_floor`", "> 0"],
        ),
        (
            "finetune: --config with a negative learning rate",
            with_config("finetune", "neg_lr.toml"),
            vec!["`lr`", "-1"],
        ),
        (
            "finetune: --config with a misspelt key",
            with_config("finetune", "typo.toml"),
            vec!["typo.toml:2", "gama1"],
        ),
        (
            "finetune: --config with stage 5",
            with_config("finetune", "stages5.toml"),
            vec!["`stages` = 5", "1, 2, 3, 4"],
        ),
        (
            "finetune: --config with no stages",
            with_config("finetune", "stages_empty.toml"),
            vec!["`stages` is empty"],
        ),
        (
            "finetune: --config with a stage repeated",
            with_config("finetune", "stages_repeat.toml"),
            vec!["stage 1 repeats stage 1"],
        ),
        (
            "finetune: --config with stages out of order",
            with_config("finetune", "stages_order.toml"),
            vec!["stage 1 comes after stage 4"],
        ),
        (
            "eval: --report is a regular file",
            strs(&[
                "eval",
                "--controls",
                &ctl,
                "--truth",
                &ctl,
                "--report",
                &afile,
            ]),
            vec!["afile"],
        ),
        (
            "rig import: -o inside the OBJ folder",
            strs(&["rig", "import", &okobj, "-o", &okobj_out]),
            vec!["r.rig", "okobj"],
        ),
    ];
    let in_out_dir = fx.p("clash_dir");
    std::fs::create_dir_all(&in_out_dir).unwrap();
    let rig_in_dir = format!("{in_out_dir}/in.rig");
    std::fs::copy(&rig, &rig_in_dir).unwrap();
    clash.push((
        "synth performer: the rig inside the output folder",
        strs(&[
            "synth",
            "performer",
            "--rig",
            &rig_in_dir,
            "--seed",
            "1",
            "-o",
            &in_out_dir,
        ]),
        vec!["in.rig", "clash_dir"],
    ));
    for (name, args, needles) in &clash {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        cases.push(case(
            name,
            &args,
            &[
                &rig,
                &caps,
                &set,
                &cfg,
                &afile,
                &okobj,
                &in_out_dir,
                &fx.p("ex"),
            ],
            "",
            needles,
        ));
    }
    run_matrix(cases);
}

/// External trackers that crash, hang or answer garbage × track and finetune.
#[test]
fn bad_external_trackers() {
    let fx = fixtures();
    let rig = fx.p("demo.rig");
    let (rom3, caps) = (fx.p("rom3.npy"), fx.p("perf/captures"));
    let set = fx.p("perf/expressions.toml");
    let mut cases = Vec::new();
    let trackers = [
        (
            "crash",
            format!("external:'{BLACKBOX}' --crash-after 0"),
            vec!["exit"],
        ),
        (
            "timeout",
            format!("external?timeout=0.5:'{BLACKBOX}' --hang"),
            vec!["timeout", "gave up after 3 timeouts in a row"],
        ),
        (
            "garbage",
            format!("external:'{BLACKBOX}' --garbage"),
            vec!["malformed"],
        ),
        (
            "nan",
            format!("external:'{BLACKBOX}' --nan"),
            vec!["non-finite"],
        ),
        (
            "wrong shape",
            format!("external:'{BLACKBOX}' --wrong-shape"),
            vec!["shape"],
        ),
        (
            "not a program",
            "external:/nonexistent/tracker".to_string(),
            vec!["/nonexistent/tracker"],
        ),
        (
            "one-shot crash",
            format!("external-oneshot:'{BLACKBOX}' --crash-after 0"),
            vec!["exit"],
        ),
        (
            "one-shot timeout",
            format!("external-oneshot?timeout=0.5:'{BLACKBOX}' --hang"),
            vec!["timeout", "gave up after 3 timeouts in a row"],
        ),
        (
            "one-shot garbage",
            format!("external-oneshot:'{BLACKBOX}' --garbage"),
            vec!["unreadable"],
        ),
        (
            "answering twice",
            format!("external:'{BLACKBOX}' --answer-twice"),
            vec!["a second time", "given up"],
        ),
        (
            "answering without request ids",
            format!("external:'{BLACKBOX}' --no-id"),
            vec!["without the request's `id`"],
        ),
        (
            "a control of 1e30",
            format!("external:'{BLACKBOX}' --first-control 1e30"),
            vec![
                "1000000000000000000000000000000",
                "outside its bounds [0, 1]",
            ],
        ),
        (
            "a control of -5",
            format!("external-oneshot:'{BLACKBOX}' --first-control -5"),
            vec!["returned -5", "outside its bounds"],
        ),
    ];
    for (kind, spec, needles) in &trackers {
        cases.push(case(
            &format!("track: external tracker {kind}"),
            &[
                "track",
                "--rig",
                &rig,
                "--frames",
                &rom3,
                "-o",
                "{out}/c.csv",
                "--tracker",
                spec,
            ],
            &[&rig, &rom3],
            "c.csv",
            needles,
        ));
        cases.push(case(
            &format!("finetune: external tracker {kind}"),
            &[
                "finetune",
                "--rig",
                &rig,
                "--captures",
                &caps,
                "--expressions",
                &set,
                "-o",
                "{out}/t.rig",
                "--iterations",
                "1",
                "--stages",
                "2",
                "--tracker",
                spec,
            ],
            &[&rig, &caps],
            "t.rig",
            needles,
        ));
    }
    run_matrix(cases);
}

/// A rig with a control that moves nothing and two controls with identical shapes: `rig info`
/// lists both problems with a suggestion (and `--json` as `issues`); `track` warns on stderr
/// and still never writes a non-finite control.
#[test]
fn singular_rigs_are_reported() {
    let fx = fixtures();
    const QUAD: &str = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n";
    const UP: &str = "v 0 0 0\nv 1 0 0\nv 1 1 1\nv 0 1 0\nf 1 2 3 4\n";
    fx.write("singular/neutral.obj", QUAD);
    fx.write("singular/jawOpen.obj", UP);
    fx.write("singular/jawOpenCopy.obj", UP);
    fx.write("singular/dead.obj", QUAD);
    fx.write(
        "singular/side.obj",
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1.5 0\nf 1 2 3 4\n",
    );
    let rig = fx.p("singular.rig");
    run_ok(&["rig", "import", &fx.p("singular"), "-o", &rig]);
    let out = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_facecal"))
            .args(args)
            .output()
            .unwrap()
    };
    let info = out(&["rig", "info", &rig]);
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(info.status.success());
    assert!(
        text.contains("`dead` moves no vertex") && text.contains("--exclude dead"),
        "{text}"
    );
    assert!(
        text.contains("`jawOpen` and `jawOpenCopy` have identical shapes")
            && text.contains("cannot tell them apart"),
        "{text}"
    );
    let json: serde_json::Value =
        serde_json::from_slice(&out(&["rig", "info", &rig, "--json"]).stdout).unwrap();
    assert_eq!(json["issues"].as_array().unwrap().len(), 2, "{json}");
    // Track a frame of the rig: a warning, finite controls.
    let frame = fx.p("singular/jawOpen.obj");
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("c.csv");
    let t = out(&[
        "track",
        "--rig",
        &rig,
        "--frames",
        &frame,
        "-o",
        csv.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&t.stderr);
    assert!(t.status.success(), "{err}");
    assert!(
        err.contains("warning") && err.contains("jawOpenCopy"),
        "{err}"
    );
    let table = std::fs::read_to_string(&csv).unwrap();
    for v in table.lines().skip(1).flat_map(|l| l.split(',').skip(1)) {
        assert!(v.parse::<f64>().unwrap().is_finite(), "{table}");
    }
}

/// `facecal … | head`: a reader that goes away ends facecal quietly (status 141, no panic).
#[cfg(unix)]
#[test]
fn closed_stdout_is_not_a_panic() {
    use std::process::Stdio;
    let rig = fixtures().p("demo.rig");
    let mut child = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(["rig", "info", &rig])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Close the read end before facecal writes: its first println! meets a broken pipe.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(out.status.code(), Some(141), "{err}");
}
