//! `.npy` and `.npz` arrays (`io::npy::parse_array_bytes`): the same bytes read as both.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    for name in ["fuzz.npy", "fuzz.npz"] {
        if let Ok(a) = facecal::io::npy::parse_array_bytes(Path::new(name), data, None) {
            assert_eq!(a.shape.iter().product::<usize>(), a.data.len());
        }
    }
});
