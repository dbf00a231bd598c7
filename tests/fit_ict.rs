//! `facecal::fit` on the ICT-FaceKit rig with one of its identities. Data: `$FACECAL_ICT_DIR`,
//! else `<repo>/../shared/data/ict-facekit`; when missing the test is reported as ignored
//! with that reason (`build.rs`), unless `FACECAL_REQUIRE_DATA=1`, where it fails.

use facecal::fit::{fit_neutral, Warp};
use facecal::io::{self, AnyRig, ImportOptions};
use facecal::rig::RigExt;
use std::io::Write;

mod common;
use common::ict_dir;

#[test]
#[cfg_attr(
    facecal_no_ict,
    ignore = "needs the ICT-FaceKit data (FACECAL_ICT_DIR or ../shared/data/ict-facekit)"
)]
fn ict_identity_fit_plain_and_rbf() {
    let Some(dir) = ict_dir() else { return };
    let (rig, _) = io::import_rig(&dir, &ImportOptions::default()).expect("ICT import");
    let person = io::read_mesh(&dir.join("identity003.obj"))
        .unwrap()
        .positions;
    let mut plain = AnyRig::Blendshape(rig.clone());
    let r = fit_neutral(&mut plain, &person, Warp::None).unwrap();
    assert!(r.neutral_change_rms > 0.0);
    assert_eq!(plain.as_blendshape().unwrap().neutral(), &person[..]);
    assert_eq!(plain.as_rig().params(), rig.params());
    let mut warped = AnyRig::Blendshape(rig.clone());
    let r = fit_neutral(&mut warped, &person, Warp::Rbf).unwrap();
    let _ = writeln!(std::io::stderr(), "ICT identity003 RBF fit: {r:?}");
    assert_eq!(warped.as_blendshape().unwrap().neutral(), &person[..]);
    // The smooth warp explains most of the identity change, and the deltas change but stay
    // of the same size (a warp, not a blow-up).
    assert!(r.warp_residual_rms < 0.5 * r.neutral_change_rms, "{r:?}");
    let (a, b) = (rig.params(), warped.as_rig().params());
    let na = a.iter().map(|x| x * x).sum::<f64>().sqrt();
    let nd = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(nd > 0.0 && nd < 0.5 * na, "delta change {nd} vs norm {na}");
}
