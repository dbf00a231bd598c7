//! What an external tracker sends back (docs/external-tracker.md): the first line is a
//! JSON-lines answer (`tracker::external::parse_answer`), the rest the `.npy` controls file it
//! wrote (`check_controls` for 2 frames of 3 controls). Also the command-line splitter.
#![no_main]
use facecal::tracker::external::{check_controls, parse_answer, split_command};
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let (line, rest) = match data.iter().position(|&b| b == b'\n') {
        Some(k) => (&data[..k], &data[k + 1..]),
        None => (data, &[][..]),
    };
    if let Ok(line) = std::str::from_utf8(line) {
        let _ = parse_answer(line);
        let _ = split_command(line);
    }
    if let Ok(a) = facecal::io::npy::parse_array_bytes(Path::new("controls.npy"), rest, None) {
        if let Ok(c) = check_controls(a, 2, 3) {
            assert_eq!(c.len(), 6);
            assert!(c.iter().all(|x| x.is_finite()));
        }
    }
});
