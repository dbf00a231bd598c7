//! Benchmarks of the ICT-FaceKit import and of loading its rig file. Skipped (with a message)
//! when the data is missing: `$FACECAL_ICT_DIR`, else `<repo>/../shared/data/ict-facekit`.

/// The allocator of the `facecal` binary (src/main.rs), so the benches time what users run.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use criterion::{criterion_group, criterion_main, Criterion};
use facecal::io::{import_rig, ImportOptions, RigFile, RigMeta};
use std::path::PathBuf;

fn ict_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("FACECAL_ICT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ict-facekit")
        });
    dir.join("generic_neutral_mesh.obj")
        .is_file()
        .then_some(dir)
}

fn bench(c: &mut Criterion) {
    let Some(dir) = ict_dir() else {
        eprintln!("SKIPPED: ICT data not found (set FACECAL_ICT_DIR)");
        return;
    };
    let mut g = c.benchmark_group("ict");
    g.sample_size(10);
    g.bench_function("import_obj_folder", |b| {
        b.iter(|| import_rig(&dir, &ImportOptions::default()).expect("import"))
    });
    let (rig, _) = import_rig(&dir, &ImportOptions::default()).expect("import");
    let tmp = tempfile::tempdir().expect("tempdir");
    let path = tmp.path().join("ict.rig");
    RigFile::new(rig, RigMeta::default())
        .save(&path)
        .expect("save");
    g.bench_function("load_rig_file", |b| {
        b.iter(|| RigFile::load(&path).expect("load"))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
