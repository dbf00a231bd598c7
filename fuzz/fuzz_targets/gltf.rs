//! glTF 2.0 / GLB rigs (`io::gltf::parse_gltf_rig`), embedded buffers only (no file access).
#![no_main]
use facecal::rig::Rig;
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(rig) = facecal::io::gltf::parse_gltf_rig(Path::new("fuzz.glb"), data, None) {
        // Whatever loads must be usable.
        let c = vec![0.5; rig.n_controls()];
        assert_eq!(rig.eval(&c, rig.params()).len(), rig.n_outputs());
    }
});
