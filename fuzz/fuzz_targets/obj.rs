//! OBJ meshes (`io::obj::parse_obj`): any bytes give a mesh or an error, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(mesh) = facecal::io::obj::parse_obj(Path::new("fuzz.obj"), data) {
        // What parses is consistent: whole vertices, faces inside the vertex range.
        assert_eq!(mesh.positions.len() % 3, 0);
        if let Some(t) = &mesh.topology {
            let nv = mesh.n_vertices() as u32;
            assert!(t.faces.iter().flatten().all(|&v| v < nv));
        }
    }
});
