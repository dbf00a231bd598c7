//! Expression-set TOML (`expressions::ExpressionSet::parse`), resolved against the demo rig.
#![no_main]
use facecal::expressions::{ExpressionSet, MaskSpec};
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use std::sync::OnceLock;

fn rig() -> &'static facecal::rig::BlendshapeRig {
    static RIG: OnceLock<facecal::rig::BlendshapeRig> = OnceLock::new();
    RIG.get_or_init(facecal::rig::demo::demo_rig)
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(set) = ExpressionSet::parse(text, Path::new("fuzz/set.toml")) {
        // Mask files would be read from disk: resolve only sets without them.
        if set
            .expressions
            .iter()
            .all(|e| !matches!(e.mask, MaskSpec::File(_)))
        {
            let _ = set.resolve(rig());
        }
    }
});
