//! Control tables (`io::controls::parse_controls[_raw]`): the same bytes as CSV, JSON and
//! `.npy`, with the file's own columns and mapped onto the demo rig's controls.
#![no_main]
use facecal::io::controls::{parse_controls, parse_controls_raw};
use libfuzzer_sys::fuzz_target;
use std::path::Path;

const NAMES: [&str; 4] = ["jawOpen", "eyeBlinkLeft", "eyeBlinkRight", "mouthSmileLeft"];

fuzz_target!(|data: &[u8]| {
    let names: Vec<String> = NAMES.iter().map(|s| s.to_string()).collect();
    for file in ["fuzz.csv", "fuzz.json", "fuzz.npy"] {
        let p = Path::new(file);
        if let Ok(t) = parse_controls_raw(p, data, Some(&names)) {
            assert!(t.frames.iter().all(|r| r.len() == t.names.len()));
            assert_eq!(t.frame_ids.len(), t.frames.len());
        }
        if let Ok(t) = parse_controls(p, data, &names) {
            assert_eq!(t.names, names);
            assert!(t.frames.iter().flatten().all(|x| x.is_finite()));
        }
    }
});
