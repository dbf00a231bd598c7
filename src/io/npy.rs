//! `.npy` / `.npz` arrays of float32 or float64, C or Fortran order, either endianness.
//! In memory every array is f64 in C (row-major) order ([`Array`]).

use crate::error::{Error, Result};
use crate::io::atomic_write;
use npyz::WriterBuilder;
use rayon::prelude::*;
use std::io::{Read, Seek};
use std::path::Path;

/// An n-dimensional f64 array in C order.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Entries, row-major.
    pub data: Vec<f64>,
}

/// Element type written to a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    /// `<f4`.
    F32,
    /// `<f8`.
    F64,
}

/// Reads an array from `.npy`, or from `.npz` (the array `name`, or else the only array, or
/// else an error listing the names).
pub fn read_array(path: &Path, name: Option<&str>) -> Result<Array> {
    let f = crate::files::open(path)?;
    read_array_from(path, std::io::BufReader::new(f), name)
}

/// The length of the rows an array is read in, from its shape (C order); an error refuses the
/// shape. It must divide the number of values.
pub type RowLength<'a> = &'a dyn Fn(&[usize]) -> Result<usize>;

/// [`read_array`] split into rows of the length `row_len` gives for the array's shape (e.g. the
/// frames of an (F, V, 3) take): the shape and the rows. Each row is read into its own vector,
/// so the array is never held twice (C order; a Fortran-order array is read whole, then
/// split).
pub fn read_array_rows(
    path: &Path,
    name: Option<&str>,
    row_len: RowLength,
) -> Result<(Vec<usize>, Vec<Vec<f64>>)> {
    let f = crate::files::open(path)?;
    read_rows_from(path, std::io::BufReader::new(f), name, row_len)
}

/// The array names of an `.npz` file. An archive holding one name twice (two zip entries
/// `a.npy`, or `a` and `a.npy`) is an error naming the key: the zip reader would silently
/// keep one of them.
pub fn npz_names(path: &Path) -> Result<Vec<String>> {
    let bytes = crate::files::read(path)?;
    if let Some(entries) = zip_entry_names(&bytes) {
        let mut seen = std::collections::HashSet::new();
        if let Some(e) = entries.iter().find(|e| !e.ends_with(".npy")) {
            return Err(Error::parse(
                path,
                None,
                format!("the archive holds `{e}`, which is not an .npy array; expected only arrays (`<key>.npy`)"),
            ));
        }
        for e in &entries {
            let key = e.strip_suffix(".npy").unwrap_or(e);
            if !seen.insert(key.to_string()) {
                return Err(Error::parse(
                    path,
                    None,
                    format!(
                        "the archive holds the array `{key}` twice; expected one entry per key"
                    ),
                ));
            }
        }
    }
    let z = npyz::npz::NpzArchive::new(std::io::Cursor::new(&bytes))
        .map_err(|e| Error::parse(path, None, format!("not a valid .npz archive: {e}")))?;
    Ok(z.array_names().map(str::to_string).collect())
}

/// The entry names of a zip archive's central directory, in order, duplicates kept (None when
/// it cannot be read here, e.g. zip64; the zip reader then judges the archive).
fn zip_entry_names(b: &[u8]) -> Option<Vec<String>> {
    let u16_at = |i: usize| {
        b.get(i..i + 2)
            .map(|s| u16::from_le_bytes([s[0], s[1]]) as usize)
    };
    let u32_at = |i: usize| {
        b.get(i..i + 4)
            .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as usize)
    };
    // The end-of-central-directory record: 22 bytes + a comment of up to 65535 bytes.
    let lowest = b.len().saturating_sub(22 + 65535);
    let eocd = (lowest..=b.len().checked_sub(22)?)
        .rev()
        .find(|&i| b[i..i + 4] == [0x50, 0x4b, 0x05, 0x06])?;
    let count = u16_at(eocd + 10)?;
    let mut at = u32_at(eocd + 16)?;
    let mut names = Vec::with_capacity(count);
    for _ in 0..count {
        if b.get(at..at + 4)? != [0x50, 0x4b, 0x01, 0x02] {
            return None;
        }
        let (n, x, c) = (u16_at(at + 28)?, u16_at(at + 30)?, u16_at(at + 32)?);
        names.push(String::from_utf8_lossy(b.get(at + 46..at + 46 + n)?).into_owned());
        at += 46 + n + x + c;
    }
    Some(names)
}

/// Parses an array from memory, `.npy` or `.npz` by the extension of `path` (which names the
/// file in errors), as [`read_array`] does.
pub fn parse_array_bytes(path: &Path, bytes: &[u8], name: Option<&str>) -> Result<Array> {
    read_array_from(path, std::io::Cursor::new(bytes), name)
}

/// Reads an array from a reader, `.npy` or `.npz` by the extension of `path` (which names the
/// file in errors).
pub fn read_array_from<R: Read + Seek>(
    path: &Path,
    reader: R,
    name: Option<&str>,
) -> Result<Array> {
    let whole = |shape: &[usize]| Ok(shape.iter().product());
    let (shape, rows) = read_rows_from(path, reader, name, &whole)?;
    Ok(Array {
        shape,
        data: rows.into_iter().next().unwrap_or_default(),
    })
}

/// [`read_array_from`] in rows ([`read_array_rows`]).
fn read_rows_from<R: Read + Seek>(
    path: &Path,
    reader: R,
    name: Option<&str>,
    row_len: RowLength,
) -> Result<(Vec<usize>, Vec<Vec<f64>>)> {
    if crate::io::extension(path) == "npz" {
        let mut z = npyz::npz::NpzArchive::new(reader)
            .map_err(|e| Error::parse(path, None, format!("not a valid .npz archive: {e}")))?;
        let names: Vec<String> = z.array_names().map(str::to_string).collect();
        let chosen = match name {
            Some(n) if names.iter().any(|m| m == n) => n.to_string(),
            Some(n) => {
                return Err(Error::parse(
                    path,
                    None,
                    format!("has no array `{n}`; it holds {names:?}"),
                ))
            }
            None if names.len() == 1 => names[0].clone(),
            None => {
                return Err(Error::parse(
                    path,
                    None,
                    format!(
                        "holds {} arrays {names:?}; expected exactly one",
                        names.len()
                    ),
                ))
            }
        };
        let mut file = z
            .zip_archive()
            .by_name(&npyz::npz::file_name_from_array_name(&chosen))
            .map_err(|e| Error::parse(path, None, format!("array `{chosen}`: {e}")))?;
        let header = npyz::NpyHeader::from_reader(&mut file)
            .map_err(|e| Error::parse(path, None, format!("array `{chosen}`: {e}")))?;
        let out = decode(path, &header, &mut file, Some(&chosen), None, row_len)?;
        // As for a plain .npy: the member holds exactly what its header declares.
        let mut more = [0u8; 1];
        if file.read(&mut more).map_err(|e| Error::io(path, e))? > 0 {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "array `{chosen}`: its header declares the shape {:?} but the member holds more data; the header does not describe the data",
                    out.0
                ),
            ));
        }
        Ok(out)
    } else {
        let mut reader = reader;
        let data_bytes = check_header(path, &mut reader)?;
        let header = npyz::NpyHeader::from_reader(&mut reader)
            .map_err(|e| Error::parse(path, None, format!("not a valid .npy file: {e}")))?;
        decode(path, &header, reader, None, data_bytes, row_len)
    }
}

/// Deepest bracket nesting a `.npy` header may have. A real header is a dict holding a shape
/// tuple (structured dtypes nest a few levels more).
const MAX_HEADER_NESTING: usize = 16;

/// Checks a `.npy` header before npyz parses it, and returns the number of data bytes after it
/// (None when the start is not a well-formed header: left to npyz to report). Refuses
/// - a header length that runs past the end of the file: npyz allocates the header length
///   first (found by `cargo fuzz run npy`: a 67-byte file asking for a 4 GB header);
/// - a header whose brackets nest deeper than [`MAX_HEADER_NESTING`]: npyz's Python-literal
///   parser backtracks exponentially in the depth (found by `cargo fuzz run npy`: a 118-byte
///   header of `[[[[…` ran for more than 10 s).
///
/// Leaves `reader` where it was.
fn check_header<R: Read + Seek>(path: &Path, reader: &mut R) -> Result<Option<u64>> {
    let io = |e: std::io::Error| Error::io(path, e);
    let start = reader.stream_position().map_err(io)?;
    let total = reader.seek(std::io::SeekFrom::End(0)).map_err(io)? - start;
    reader.seek(std::io::SeekFrom::Start(start)).map_err(io)?;
    let mut data_bytes = None;
    let mut pre = Vec::with_capacity(12);
    reader.by_ref().take(12).read_to_end(&mut pre).map_err(io)?;
    let header_len = match pre.get(6) {
        _ if pre.len() < 12 || !pre.starts_with(b"\x93NUMPY") => None,
        Some(1) => Some((10, u16::from_le_bytes([pre[8], pre[9]]) as u64)),
        Some(2 | 3) => Some((
            12,
            u32::from_le_bytes([pre[8], pre[9], pre[10], pre[11]]) as u64,
        )),
        _ => None,
    };
    if let Some((offset, len)) = header_len {
        if offset + len > total {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "not a valid .npy file: its header length {len} runs past the end of the \
                     file ({total} bytes)"
                ),
            ));
        }
        data_bytes = Some(total - offset - len);
        reader
            .seek(std::io::SeekFrom::Start(start + offset))
            .map_err(io)?;
        let mut header = Vec::new();
        reader
            .by_ref()
            .take(len.min(1 << 20))
            .read_to_end(&mut header)
            .map_err(io)?;
        let (mut depth, mut deepest) = (0usize, 0usize);
        for &b in &header {
            match b {
                b'(' | b'[' | b'{' => {
                    depth += 1;
                    deepest = deepest.max(depth);
                }
                b')' | b']' | b'}' => depth = depth.saturating_sub(1),
                _ => {}
            }
        }
        if deepest > MAX_HEADER_NESTING {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "not a valid .npy file: its header nests brackets {deepest} deep; expected a \
                     dict {{'descr': …, 'fortran_order': …, 'shape': (…)}}"
                ),
            ));
        }
    }
    reader.seek(std::io::SeekFrom::Start(start)).map_err(io)?;
    Ok(data_bytes)
}

/// Decodes the data after `header`, which `reader` is positioned at, in rows of `row_len`
/// (C order): the shape and the rows. `data_bytes` (when known) bounds what the shape may ask
/// for, so a header claiming a huge shape is an error, not a huge allocation.
fn decode<R: Read>(
    path: &Path,
    header: &npyz::NpyHeader,
    mut reader: R,
    array: Option<&str>,
    data_bytes: Option<u64>,
    row_len: RowLength,
) -> Result<(Vec<usize>, Vec<Vec<f64>>)> {
    let what = array.map(|a| format!("array `{a}`: ")).unwrap_or_default();
    let shape: Vec<usize> = header.shape().iter().map(|&d| d as usize).collect();
    let order = header.order();
    let (dtype, endian) = match header.dtype() {
        npyz::DType::Plain(t) => (t.to_string(), Some(t.endianness())),
        other => (format!("{other:?}"), None),
    };
    let bad = |e: std::io::Error| {
        Error::parse(path, None, format!("{what}truncated or corrupt data: {e}"))
    };
    // The dtype first: a float16 or integer array is named as such, not as truncated.
    let item = match dtype.get(1..) {
        Some("f8") => 8u128,
        Some("f4") => 4,
        _ => {
            return Err(Error::parse(
                path,
                None,
                format!("{what}dtype `{dtype}`; expected float32 or float64"),
            ))
        }
    };
    let need = shape.iter().fold(item, |a, &d| a.saturating_mul(d as u128));
    if let Some(have) = data_bytes {
        if need > have as u128 {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "{what}truncated: its shape {shape:?} needs {need} bytes of data, the file \
                     holds {have}"
                ),
            ));
        }
        if need < have as u128 {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "{what}its header declares the shape {shape:?} ({need} bytes of data) but \
                     the file holds {have} bytes: the header does not describe the data (was \
                     the file written with another shape, or appended to?)"
                ),
            ));
        }
    }
    let n: usize = shape.iter().product();
    // Reserved up front, but never more than the file's data can hold, so a forged shape
    // cannot make it allocate.
    let cap = data_bytes.map_or(n.min(1 << 20), |b| n.min((b / item as u64) as usize));
    let m = row_len(&shape)?;
    if n == 0 {
        return Ok((shape, Vec::new()));
    }
    if m == 0 || n % m != 0 {
        return Err(Error::parse(
            path,
            None,
            format!("{what}its shape {shape:?} does not split into rows of {m} values"),
        ));
    }
    let short = |got: usize| {
        Error::parse(
            path,
            None,
            format!("{what}holds {got} values; its shape {shape:?} needs {n}"),
        )
    };
    // npyz's header parser refuses a float without a byte order (`|f8`).
    let big = match endian {
        Some(npyz::Endianness::Big) => true,
        Some(npyz::Endianness::Little) => false,
        _ => {
            return Err(Error::parse(
                path,
                None,
                format!("{what}dtype `{dtype}`; expected float32 or float64 of one byte order"),
            ))
        }
    };
    let (f64s, item) = (item == 8, item as usize);
    if order == npyz::Order::C {
        let mut block = vec![0u8; m.min(1 << 20) * item];
        let mut rows = Vec::with_capacity((n / m).min(cap / m + 1));
        for r in 0..n / m {
            let row =
                read_floats(&mut reader, m, m.min(cap), f64s, big, &mut block).map_err(bad)?;
            if row.len() < m {
                return Err(short(r * m + row.len()));
            }
            rows.push(row);
        }
        return Ok((shape, rows));
    }
    // Fortran order: read whole, reordered, then split.
    let mut block = vec![0u8; n.min(1 << 20) * item];
    let data = read_floats(&mut reader, n, cap, f64s, big, &mut block).map_err(bad)?;
    if data.len() != n {
        return Err(short(data.len()));
    }
    let data = fortran_to_c(&shape, &data);
    let rows = if m == n {
        vec![data]
    } else {
        data.par_chunks(m).map(<[f64]>::to_vec).collect()
    };
    Ok((shape, rows))
}

/// Up to `n` float64 (`f64s`) or float32 values of the given byte order from `reader`, read
/// through `block` (a whole number of values long, at least one): fewer when the data ends
/// early (the caller names the shortfall). npyz's element iterator, one read of 8 bytes per
/// value, takes 0.65-0.72 s on the skinned rig's 270 MB range of motion; this 0.38-0.42 s,
/// most of it the kernel's copy of the file.
fn read_floats<R: Read>(
    reader: &mut R,
    n: usize,
    cap: usize,
    f64s: bool,
    big: bool,
    block: &mut [u8],
) -> std::io::Result<Vec<f64>> {
    let item = if f64s { 8 } else { 4 };
    let mut out = Vec::with_capacity(cap);
    while out.len() < n {
        let want = (n - out.len()).min(block.len() / item) * item;
        let got = read_up_to(reader, &mut block[..want])?;
        let whole = got - got % item;
        out.extend(
            block[..whole]
                .chunks_exact(item)
                .map(|b| match (f64s, big) {
                    (true, false) => f64::from_le_bytes(b.try_into().expect("8 bytes")),
                    (true, true) => f64::from_be_bytes(b.try_into().expect("8 bytes")),
                    (false, false) => f32::from_le_bytes(b.try_into().expect("4 bytes")) as f64,
                    (false, true) => f32::from_be_bytes(b.try_into().expect("4 bytes")) as f64,
                }),
        );
        if got < want {
            break;
        }
    }
    Ok(out)
}

/// Fills `buf` from `reader` as far as the data goes: the bytes read (fewer than `buf.len()`
/// only at the end of the data).
fn read_up_to<R: Read>(reader: &mut R, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match reader.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(k) => got += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

/// Reorders Fortran-order (column-major) data of `shape` into C order.
fn fortran_to_c(shape: &[usize], data: &[f64]) -> Vec<f64> {
    let nd = shape.len();
    if nd < 2 {
        return data.to_vec();
    }
    let mut out = vec![0.0; data.len()];
    // Strides of the Fortran layout.
    let mut fstride = vec![1usize; nd];
    for k in 1..nd {
        fstride[k] = fstride[k - 1] * shape[k - 1];
    }
    let mut idx = vec![0usize; nd];
    for o in out.iter_mut() {
        let src: usize = idx.iter().zip(&fstride).map(|(i, s)| i * s).sum();
        *o = data[src];
        for k in (0..nd).rev() {
            idx[k] += 1;
            if idx[k] < shape[k] {
                break;
            }
            idx[k] = 0;
        }
    }
    out
}

fn check_len(path: &Path, shape: &[usize], n: usize) -> Result<()> {
    let want: usize = shape.iter().product();
    if want != n {
        return Err(Error::shape(
            format!("data for {}", path.display()),
            format!("{want} values for shape {shape:?}"),
            n,
        ));
    }
    Ok(())
}

/// Writes a float64 `.npy` array (C order), atomically.
pub fn write_npy_f64(path: &Path, shape: &[usize], data: &[f64]) -> Result<()> {
    write_npy(path, shape, data, Dtype::F64)
}

/// Writes a float64 `.npy` array of `shape` (C order) atomically, its rows of `row_len`
/// values handed over one at a time: `fill` calls `out(row)` for every row in order (a row of
/// another length, or a total other than the shape's, is an error). Memory holds one row.
pub fn write_npy_f64_rows<F>(path: &Path, shape: &[usize], row_len: usize, fill: F) -> Result<()>
where
    F: FnOnce(&mut dyn FnMut(&[f64]) -> Result<()>) -> Result<()>,
{
    let total: usize = shape.iter().product();
    let shape64: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    atomic_write(path, |w| {
        let io = |e| Error::io(path, e);
        let mut wr = npyz::WriteOptions::<f64>::new()
            .default_dtype()
            .shape(&shape64)
            .writer(w)
            .begin_nd()
            .map_err(io)?;
        let mut written = 0usize;
        fill(&mut |row: &[f64]| {
            if row.len() != row_len || written + row.len() > total {
                return Err(Error::shape(
                    format!("row {} of {}", written / row_len.max(1), path.display()),
                    row_len,
                    row.len(),
                ));
            }
            written += row.len();
            wr.extend(row.iter().copied()).map_err(io)
        })?;
        check_len(path, shape, written)?;
        wr.finish().map_err(io)
    })
}

/// Writes a `.npy` array (C order) as float32 or float64, atomically.
pub fn write_npy(path: &Path, shape: &[usize], data: &[f64], dtype: Dtype) -> Result<()> {
    check_len(path, shape, data.len())?;
    if dtype == Dtype::F64 {
        return write_npy_f64_rows(path, shape, data.len(), |out| out(data));
    }
    let shape64: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    // float32
    atomic_write(path, |w| {
        let io = |e| Error::io(path, e);
        let mut wr = npyz::WriteOptions::<f32>::new()
            .default_dtype()
            .shape(&shape64)
            .writer(w)
            .begin_nd()
            .map_err(io)?;
        wr.extend(data.iter().map(|&x| x as f32)).map_err(io)?;
        wr.finish().map_err(io)
    })
}

/// Writes several float64 arrays into one `.npz` archive (uncompressed), atomically.
pub fn write_npz_f64(path: &Path, arrays: &[(&str, &[usize], &[f64])]) -> Result<()> {
    for (_, shape, data) in arrays {
        check_len(path, shape, data.len())?;
    }
    atomic_write(path, |w| {
        let io = |e| Error::io(path, e);
        let mut buf = std::io::Cursor::new(Vec::new());
        {
            let mut z = npyz::npz::NpzWriter::new(&mut buf);
            for (name, shape, data) in arrays {
                let shape64: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
                let opts = npyz::zip::write::FileOptions::default()
                    .compression_method(npyz::zip::CompressionMethod::Stored);
                let mut wr = z
                    .array::<f64>(name, opts)
                    .map_err(io)?
                    .default_dtype()
                    .shape(&shape64)
                    .begin_nd()
                    .map_err(io)?;
                wr.extend(data.iter().copied()).map_err(io)?;
                wr.finish().map_err(io)?;
            }
            z.zip_writer()
                .finish()
                .map_err(|e| Error::parse(path, None, format!("writing the archive: {e}")))?;
        }
        std::io::Write::write_all(w, buf.get_ref()).map_err(io)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A one-entry zip archive (stored, no compression) holding `data` as `name`.
    fn stored_zip(name: &str, data: &[u8]) -> Vec<u8> {
        let crc = {
            let mut c = 0xFFFF_FFFFu32;
            for &b in data {
                c ^= u32::from(b);
                for _ in 0..8 {
                    c = if c & 1 != 0 {
                        (c >> 1) ^ 0xEDB8_8320
                    } else {
                        c >> 1
                    };
                }
            }
            !c
        };
        let (n, len) = (name.len() as u16, data.len() as u32);
        let mut z = Vec::new();
        z.extend(0x0403_4b50u32.to_le_bytes());
        z.extend([20u8, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
        z.extend(crc.to_le_bytes());
        z.extend(len.to_le_bytes());
        z.extend(len.to_le_bytes());
        z.extend(n.to_le_bytes());
        z.extend(0u16.to_le_bytes());
        z.extend(name.as_bytes());
        z.extend(data);
        let cd = z.len() as u32;
        z.extend(0x0201_4b50u32.to_le_bytes());
        z.extend([20u8, 0, 20, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
        z.extend(crc.to_le_bytes());
        z.extend(len.to_le_bytes());
        z.extend(len.to_le_bytes());
        z.extend(n.to_le_bytes());
        z.extend([0u8; 12]);
        z.extend(0u32.to_le_bytes());
        z.extend(name.as_bytes());
        let cd_len = z.len() as u32 - cd;
        z.extend(0x0605_4b50u32.to_le_bytes());
        z.extend([0u8, 0, 0, 0, 1, 0, 1, 0]);
        z.extend(cd_len.to_le_bytes());
        z.extend(cd.to_le_bytes());
        z.extend(0u16.to_le_bytes());
        z
    }

    /// An `.npz` member holding more data than its header declares is refused, as a plain
    /// `.npy` is (the rest would be ignored without a word).
    #[test]
    fn npz_members_hold_what_their_header_declares() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.npy");
        write_npy_f64(&p, &[3], &[1.0, 2.0, 3.0]).unwrap();
        let full = std::fs::read(&p).unwrap();
        let ok = stored_zip("a.npy", &full);
        let a = parse_array_bytes(Path::new("x.npz"), &ok, None).unwrap();
        assert_eq!(a.data, [1.0, 2.0, 3.0]);
        let head_end = 10 + u16::from_le_bytes([full[8], full[9]]) as usize;
        let header = String::from_utf8(full[10..head_end].to_vec()).unwrap();
        let fewer = header.replace("(3, )", "(2, )");
        assert_ne!(header, fewer);
        let bad = stored_zip(
            "a.npy",
            &[&full[..10], fewer.as_bytes(), &full[head_end..]].concat(),
        );
        let e = parse_array_bytes(Path::new("x.npz"), &bad, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.npz") && e.contains("holds more data"), "{e}");
        // An entry that is not an array is named, not skipped without a word.
        let p = d.path().join("notes.npz");
        std::fs::write(&p, stored_zip("readme.txt", b"hello")).unwrap();
        let e = npz_names(&p).unwrap_err().to_string();
        assert!(
            e.contains("notes.npz") && e.contains("`readme.txt`, which is not an .npy"),
            "{e}"
        );
    }

    /// The central directory lists every entry, duplicates included; an archive with a key
    /// twice (`a.npy` twice, or `a` and `a.npy`) is refused naming it.
    #[test]
    fn npz_with_a_key_twice_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let ok = dir.path().join("ok.npz");
        write_npz_f64(&ok, &[("a", &[2], &[1.0, 2.0]), ("b", &[1], &[3.0])]).unwrap();
        assert_eq!(
            zip_entry_names(&std::fs::read(&ok).unwrap()).unwrap(),
            ["a.npy", "b.npy"]
        );
        assert_eq!(npz_names(&ok).unwrap().len(), 2);
        let dup = dir.path().join("dup.npz");
        write_npz_f64(&dup, &[("a", &[1], &[1.0]), ("a", &[1], &[2.0])]).unwrap();
        let e = npz_names(&dup).unwrap_err().to_string();
        assert!(e.contains("dup.npz") && e.contains("`a` twice"), "{e}");
        assert!(zip_entry_names(b"not a zip").is_none());
    }

    fn fortran_file(dir: &Path, typestr: &str, shape: &[u64], bytes: &[u8]) -> std::path::PathBuf {
        // Hand-made .npy v1.0 with fortran_order True.
        let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
        let mut header = format!(
            "{{'descr': '{typestr}', 'fortran_order': True, 'shape': ({},), }}",
            dims.join(", ")
        );
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend((header.len() as u16).to_le_bytes());
        out.extend(header.as_bytes());
        out.extend(bytes);
        let p = dir.join(format!("f_{typestr}.npy").replace(['<', '>'], ""));
        std::fs::write(&p, out).unwrap();
        p
    }

    #[test]
    fn npy_round_trip_f32_f64() {
        let dir = tempfile::tempdir().unwrap();
        let data: Vec<f64> = (0..24).map(|i| i as f64 * 0.5 - 3.0).collect();
        for dt in [Dtype::F32, Dtype::F64] {
            let p = dir.path().join(format!("a{dt:?}.npy"));
            write_npy(&p, &[2, 4, 3], &data, dt).unwrap();
            let a = read_array(&p, None).unwrap();
            assert_eq!(a.shape, vec![2, 4, 3]);
            assert_eq!(a.data, data);
        }
    }

    #[test]
    fn fortran_order_is_transposed() {
        let dir = tempfile::tempdir().unwrap();
        // A 2×3 matrix [[0,1,2],[3,4,5]] stored column-major: 0 3 1 4 2 5.
        let col_major = [0.0f64, 3.0, 1.0, 4.0, 2.0, 5.0];
        let b8: Vec<u8> = col_major.iter().flat_map(|x| x.to_le_bytes()).collect();
        let p = fortran_file(dir.path(), "<f8", &[2, 3], &b8);
        let a = read_array(&p, None).unwrap();
        assert_eq!(a.data, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        let b4: Vec<u8> = col_major
            .iter()
            .flat_map(|&x| (x as f32).to_le_bytes())
            .collect();
        let p = fortran_file(dir.path(), "<f4", &[2, 3], &b4);
        assert_eq!(
            read_array(&p, None).unwrap().data,
            vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        );
        // 3-d: shape (2,2,2), C value at (i,j,k) = 4i+2j+k.
        let mut f = [0.0f64; 8];
        for i in 0..2 {
            for j in 0..2 {
                for k in 0..2 {
                    f[i + 2 * j + 4 * k] = (4 * i + 2 * j + k) as f64;
                }
            }
        }
        let b: Vec<u8> = f.iter().flat_map(|x| x.to_le_bytes()).collect();
        let p = fortran_file(dir.path(), "<f8", &[2, 2, 2], &b);
        assert_eq!(
            read_array(&p, None).unwrap().data,
            (0..8).map(|x| x as f64).collect::<Vec<_>>()
        );
    }

    #[test]
    fn npz_round_trip_and_names() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npz");
        write_npz_f64(
            &p,
            &[("x", &[3], &[1.0, 2.0, 3.0]), ("y", &[1, 2], &[4.0, 5.0])],
        )
        .unwrap();
        assert_eq!(read_array(&p, Some("y")).unwrap().data, vec![4.0, 5.0]);
        let e = read_array(&p, None).unwrap_err().to_string();
        assert!(e.contains("a.npz") && e.contains("exactly one"), "{e}");
        assert!(read_array(&p, Some("z"))
            .unwrap_err()
            .to_string()
            .contains("no array `z`"));
    }

    #[test]
    fn rows_are_the_array_split_in_every_layout() {
        let dir = tempfile::tempdir().unwrap();
        let data: Vec<f64> = (0..24).map(|i| i as f64 * 0.25 - 1.0).collect();
        let by6 = |_: &[usize]| Ok(6);
        let split =
            |a: &Array| -> Vec<Vec<f64>> { a.data.chunks(6).map(<[f64]>::to_vec).collect() };
        // C order, both widths, .npy and .npz.
        for dt in [Dtype::F32, Dtype::F64] {
            let p = dir.path().join(format!("r{dt:?}.npy"));
            write_npy(&p, &[4, 2, 3], &data, dt).unwrap();
            let (shape, rows) = read_array_rows(&p, None, &by6).unwrap();
            assert_eq!(shape, vec![4, 2, 3]);
            assert_eq!(rows, split(&read_array(&p, None).unwrap()));
        }
        let z = dir.path().join("r.npz");
        write_npz_f64(&z, &[("a", &[4, 6], &data)]).unwrap();
        assert_eq!(
            read_array_rows(&z, None, &by6).unwrap().1,
            split(&read_array(&z, None).unwrap())
        );
        // Fortran order: read whole, transposed, then split.
        let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        let f = fortran_file(dir.path(), "<f8", &[4, 6], &bytes);
        let (_, rows) = read_array_rows(&f, None, &by6).unwrap();
        assert_eq!(rows, split(&read_array(&f, None).unwrap()));
        assert_eq!(rows[0], (0..6).map(|j| data[4 * j]).collect::<Vec<f64>>());
        // A row length that does not divide the array, the shape refused, a file cut short.
        let p = dir.path().join("rF64.npy");
        let e = read_array_rows(&p, None, &|_| Ok(5))
            .unwrap_err()
            .to_string();
        assert!(e.contains("rows of 5"), "{e}");
        let no = |_: &[usize]| Err(Error::invalid("not this shape"));
        assert!(read_array_rows(&p, None, &no)
            .unwrap_err()
            .to_string()
            .contains("not this shape"));
        let zs = dir.path().join("short.npy");
        write_npy_f64(&zs, &[4, 6], &data).unwrap();
        let b = std::fs::read(&zs).unwrap();
        std::fs::write(&zs, &b[..b.len() - 8 * 9]).unwrap();
        assert!(read_array_rows(&zs, None, &by6)
            .unwrap_err()
            .to_string()
            .contains("truncated"));
        // Data that ends inside a row where its size is not known up front (an .npz entry).
        let mut cur = std::io::Cursor::new(&b[..b.len() - 8 * 9]);
        let header = npyz::NpyHeader::from_reader(&mut cur).unwrap();
        let e = decode(&zs, &header, cur, Some("a"), None, &by6)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("array `a`: holds 15 values; its shape [4, 6] needs 24"),
            "{e}"
        );
    }

    #[test]
    fn both_byte_orders_read_the_same_across_blocks() {
        // More values than one block of the reader (1 << 20), in every byte order and width.
        let dir = tempfile::tempdir().unwrap();
        let n = (1usize << 20) + 7;
        let data: Vec<f64> = (0..n).map(|i| (i as f64).sin() * 1e3).collect();
        let as_f32: Vec<f64> = data.iter().map(|&x| x as f32 as f64).collect();
        let cases: [(&str, Vec<u8>, &Vec<f64>); 4] = [
            (
                "<f8",
                data.iter().flat_map(|x| x.to_le_bytes()).collect(),
                &data,
            ),
            (
                ">f8",
                data.iter().flat_map(|x| x.to_be_bytes()).collect(),
                &data,
            ),
            (
                "<f4",
                data.iter()
                    .flat_map(|&x| (x as f32).to_le_bytes())
                    .collect(),
                &as_f32,
            ),
            (
                ">f4",
                data.iter()
                    .flat_map(|&x| (x as f32).to_be_bytes())
                    .collect(),
                &as_f32,
            ),
        ];
        for (typestr, bytes, want) in &cases {
            let p = fortran_file(dir.path(), typestr, &[n as u64], bytes);
            let a = read_array(&p, None).unwrap();
            assert_eq!(a.shape, vec![n], "{typestr}");
            assert!(a.data == **want, "{typestr}");
        }
        // The same through an .npz entry (no file size to bound the read), and cut short.
        let z = dir.path().join("big.npz");
        write_npz_f64(&z, &[("a", &[n], &data)]).unwrap();
        assert_eq!(read_array(&z, None).unwrap().data, data);
        let p = fortran_file(dir.path(), "<f8", &[n as u64 + 1], &cases[0].1);
        let e = read_array(&p, None).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
    }

    #[test]
    fn corrupt_npy_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.npy");
        std::fs::write(&p, b"not numpy at all").unwrap();
        assert!(read_array(&p, None)
            .unwrap_err()
            .to_string()
            .contains("bad.npy"));
        // Truncated data.
        let q = dir.path().join("t.npy");
        write_npy_f64(&q, &[10], &[1.0; 10]).unwrap();
        let bytes = std::fs::read(&q).unwrap();
        std::fs::write(&q, &bytes[..bytes.len() - 9]).unwrap();
        assert!(read_array(&q, None)
            .unwrap_err()
            .to_string()
            .contains("t.npy"));
        // Integer dtype.
        let b: Vec<u8> = [1i32, 2].iter().flat_map(|x| x.to_le_bytes()).collect();
        let r = fortran_file(dir.path(), "<i4", &[2, 1], &b);
        assert!(read_array(&r, None)
            .unwrap_err()
            .to_string()
            .contains("float32 or float64"));
    }
}
