//! The `.rig` file (safetensors container + JSON metadata, `io::RigFile::from_bytes`).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(f) = facecal::io::RigFile::from_bytes(Path::new("fuzz.rig"), data) {
        // Whatever loads must be usable: evaluate it and write it back.
        let r = f.rig.as_rig();
        let c = vec![0.5; r.n_controls()];
        assert_eq!(r.eval(&c, r.params()).len(), r.n_outputs());
        let _ = f.to_bytes();
    }
});
