//! Reading input files safely: only regular files (never a device, FIFO or socket such as
//! `/dev/zero`, which would be read until memory runs out), never more than a file declares,
//! and files that an asset names (a glTF buffer's `uri`) only from inside the asset's own
//! folder.
//!
//! Every reader of the crate opens its files through [`open`], [`read`] or
//! [`read_to_string`]; paths that come from inside a file go through [`resolve_within`].
//! JSON is parsed through [`json`], which refuses an object naming a key twice (serde would
//! keep one of the two values without a word).

use crate::error::{Error, Result};
use std::fs::File;
use std::io::Read;
use std::path::{Component, Path, PathBuf};

/// Parses JSON text into `T` once it has checked that no object in it names a key twice: a
/// camera with two `"K"`, a rig's metadata with two `"bounds"`, a tracker's answer with two
/// `"controls"` are errors (naming the key, the line and the column), not one of the values
/// picked silently.
pub fn json<T: serde::de::DeserializeOwned>(text: &[u8]) -> serde_json::Result<T> {
    let mut de = serde_json::Deserializer::from_slice(text);
    <UniqueKeys as serde::Deserialize>::deserialize(&mut de)?;
    de.end()?;
    serde_json::from_slice(text)
}

/// Any JSON value, checked for keys given twice in one object ([`json`]).
struct UniqueKeys;

impl<'de> serde::Deserialize<'de> for UniqueKeys {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        d.deserialize_any(UniqueKeys)
    }
}

impl<'de> serde::de::Visitor<'de> for UniqueKeys {
    type Value = UniqueKeys;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a JSON value")
    }
    fn visit_bool<E>(self, _: bool) -> std::result::Result<Self, E> {
        Ok(UniqueKeys)
    }
    fn visit_i64<E>(self, _: i64) -> std::result::Result<Self, E> {
        Ok(UniqueKeys)
    }
    fn visit_u64<E>(self, _: u64) -> std::result::Result<Self, E> {
        Ok(UniqueKeys)
    }
    fn visit_f64<E>(self, _: f64) -> std::result::Result<Self, E> {
        Ok(UniqueKeys)
    }
    fn visit_str<E>(self, _: &str) -> std::result::Result<Self, E> {
        Ok(UniqueKeys)
    }
    fn visit_unit<E>(self) -> std::result::Result<Self, E> {
        Ok(UniqueKeys)
    }
    fn visit_seq<A: serde::de::SeqAccess<'de>>(
        self,
        mut a: A,
    ) -> std::result::Result<Self, A::Error> {
        while a.next_element::<UniqueKeys>()?.is_some() {}
        Ok(UniqueKeys)
    }
    fn visit_map<A: serde::de::MapAccess<'de>>(
        self,
        mut a: A,
    ) -> std::result::Result<Self, A::Error> {
        let mut seen = std::collections::HashSet::new();
        while let Some(key) = a.next_key::<String>()? {
            if !seen.insert(key.clone()) {
                return Err(serde::de::Error::custom(format!(
                    "the key `{key}` is given twice in one object; expected each key once"
                )));
            }
            a.next_value::<UniqueKeys>()?;
        }
        Ok(UniqueKeys)
    }
}

/// Opens `path` for reading if it is a regular file (links followed). A device, FIFO, socket
/// or folder is refused with an error naming the path.
pub fn open(path: &Path) -> Result<File> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        let what = if meta.is_dir() {
            "a folder"
        } else {
            "a device, FIFO or socket"
        };
        return Err(Error::parse(
            path,
            None,
            format!("is {what}, not a regular file; expected a file to read"),
        ));
    }
    File::open(path).map_err(|e| Error::io(path, e))
}

/// The whole content of the regular file `path` (see [`open`]), read up to the length its
/// metadata declares (a file that grows while it is read is cut there).
pub fn read(path: &Path) -> Result<Vec<u8>> {
    let f = open(path)?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut out = Vec::with_capacity(usize::try_from(len).unwrap_or(0).min(1 << 30));
    f.take(len)
        .read_to_end(&mut out)
        .map_err(|e| Error::io(path, e))?;
    Ok(out)
}

/// [`read`] as UTF-8 text; invalid UTF-8 is an error naming the file.
pub fn read_to_string(path: &Path) -> Result<String> {
    String::from_utf8(read(path)?)
        .map_err(|e| Error::parse(path, None, format!("is not valid UTF-8 text: {e}")))
}

/// Reads the first `declared` bytes of the regular file `path` and no more; a shorter file is
/// an error naming `what` (e.g. `buffers[0]`) and both lengths.
pub fn read_declared(path: &Path, declared: u64, what: &str) -> Result<Vec<u8>> {
    let f = open(path)?;
    let mut out = Vec::with_capacity(usize::try_from(declared).unwrap_or(0).min(1 << 30));
    f.take(declared)
        .read_to_end(&mut out)
        .map_err(|e| Error::io(path, e))?;
    if (out.len() as u64) < declared {
        return Err(Error::parse(
            path,
            None,
            format!(
                "{what} declares {declared} bytes but the file holds only {}",
                out.len()
            ),
        ));
    }
    Ok(out)
}

/// The file that the relative reference `rel` (found in the file `owner`) names inside the
/// folder `base`. Absolute paths, drive or UNC prefixes, and references that leave `base`
/// (through `..` or through a link that points outside) are refused with an error naming
/// `owner` and `field`: a file from a stranger must never read outside its own folder.
pub fn resolve_within(owner: &Path, field: &str, base: &Path, rel: &str) -> Result<PathBuf> {
    let refuse = |why: &str| {
        Error::parse(
            owner,
            None,
            format!("{field} `{rel}` {why}; expected a path relative to the file's own folder, inside it"),
        )
    };
    let r = Path::new(rel);
    if rel.is_empty() {
        return Err(refuse("is empty"));
    }
    let mut depth = 0i64;
    for c in r.components() {
        match c {
            Component::Prefix(_) | Component::RootDir => return Err(refuse("is absolute")),
            Component::ParentDir => {
                depth -= 1;
                if depth < 0 {
                    return Err(refuse("leaves the file's folder"));
                }
            }
            Component::Normal(_) => depth += 1,
            Component::CurDir => {}
        }
    }
    let joined = base.join(r);
    // Links inside the folder may point anywhere: compare the resolved paths.
    if let (Ok(b), Ok(j)) = (base.canonicalize(), joined.canonicalize()) {
        if !j.starts_with(&b) {
            return Err(refuse("leads outside the file's folder through a link"));
        }
    }
    Ok(joined)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_with_a_key_twice_is_refused_at_any_depth() {
        #[derive(serde::Deserialize, Debug)]
        struct T {
            a: Vec<serde_json::Value>,
        }
        let ok: T = json(br#"{"a": [1, {"b": 2, "c": [3]}, "x"]}"#).unwrap();
        assert_eq!(ok.a.len(), 3);
        for (text, key, line) in [
            (&br#"{"a": [], "a": [1]}"#[..], "a", 1),
            (b"{\"a\": [{\"b\": 1,\n \"b\": 2}]}", "b", 2),
            (br#"{"a": [[{"c": {"d": 1, "d": 1}}]]}"#, "d", 1),
        ] {
            let e = json::<T>(text).unwrap_err();
            assert!(
                e.to_string().contains(&format!("`{key}` is given twice")),
                "{e}"
            );
            assert_eq!(e.line(), line, "{e}");
        }
        // Keys may repeat in different objects, and malformed JSON is still an error.
        let _: T = json(br#"{"a": [{"b": 1}, {"b": 2}]}"#).unwrap();
        assert!(json::<T>(br#"{"a": [}"#).is_err());
        assert!(json::<T>(br#"{"a": []} trailing"#).is_err());
    }

    #[test]
    fn special_files_and_folders_are_refused() {
        let e = read(Path::new("/dev/zero")).unwrap_err().to_string();
        assert!(
            e.contains("/dev/zero") && e.contains("not a regular file"),
            "{e}"
        );
        let d = tempfile::tempdir().unwrap();
        let e = read(d.path()).unwrap_err().to_string();
        assert!(e.contains("a folder"), "{e}");
        #[cfg(unix)]
        {
            let link = d.path().join("zero.obj");
            std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
            let e = read(&link).unwrap_err().to_string();
            assert!(e.contains("zero.obj") && e.contains("device"), "{e}");
        }
    }

    #[test]
    fn declared_lengths_bound_the_read() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("b.bin");
        std::fs::write(&p, [1u8; 10]).unwrap();
        assert_eq!(read_declared(&p, 4, "buffers[0]").unwrap(), vec![1u8; 4]);
        let e = read_declared(&p, 12, "buffers[0]").unwrap_err().to_string();
        assert!(e.contains("declares 12") && e.contains("only 10"), "{e}");
        assert_eq!(read(&p).unwrap().len(), 10);
    }

    #[test]
    fn references_stay_inside_the_folder() {
        let d = tempfile::tempdir().unwrap();
        let sub = d.path().join("asset");
        std::fs::create_dir_all(sub.join("bin")).unwrap();
        std::fs::write(sub.join("bin/a.bin"), b"x").unwrap();
        let owner = sub.join("a.gltf");
        assert!(resolve_within(&owner, "buffers[0].uri", &sub, "bin/a.bin").is_ok());
        assert!(resolve_within(&owner, "buffers[0].uri", &sub, "bin/../bin/a.bin").is_ok());
        for bad in [
            "/etc/passwd",
            "../../../../../etc/passwd",
            "bin/../../x",
            "",
        ] {
            let e = resolve_within(&owner, "buffers[0].uri", &sub, bad)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("a.gltf") && e.contains("buffers[0].uri"),
                "{bad}: {e}"
            );
        }
        #[cfg(unix)]
        {
            std::fs::write(d.path().join("secret"), b"s").unwrap();
            std::os::unix::fs::symlink(d.path().join("secret"), sub.join("s.bin")).unwrap();
            let e = resolve_within(&owner, "buffers[0].uri", &sub, "s.bin")
                .unwrap_err()
                .to_string();
            assert!(e.contains("through a link"), "{e}");
        }
    }
}
