//! `EXT_meshopt_compression`: decoding a compressed buffer view to the plain bytes its
//! accessors read, through the pure-Rust `meshopt-rs` port of meshoptimizer's decoders.
//!
//! Modes: `ATTRIBUTES` (vertex streams, stride a multiple of 4 up to 256) and `TRIANGLES`
//! (triangle-list indices, stride 2 or 4). Filters: `NONE`, `OCTAHEDRAL` and `EXPONENTIAL`.
//! The `INDICES` mode (index sequences of non-triangle primitives) and the `QUATERNION` filter
//! (rotations, never geometry) are errors naming them.

/// One compressed buffer view (the extension object of a `bufferViews[i]`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Compressed {
    /// Elements in the view.
    pub count: usize,
    /// Bytes per element.
    pub stride: usize,
    /// `ATTRIBUTES`, `TRIANGLES` or `INDICES`.
    pub mode: String,
    /// `NONE`, `OCTAHEDRAL`, `QUATERNION` or `EXPONENTIAL`.
    pub filter: String,
}

/// Largest decoded view accepted (bytes): a bound on what a forged count may allocate.
pub const MAX_DECODED_BYTES: usize = 1 << 31;

/// Decodes `data` (the compressed bytes) into `count × stride` plain bytes. The error is a
/// sentence for the caller to prefix with the view's name.
pub fn decode(c: &Compressed, data: &[u8]) -> Result<Vec<u8>, String> {
    let total = c
        .count
        .checked_mul(c.stride)
        .filter(|&t| t <= MAX_DECODED_BYTES)
        .ok_or_else(|| {
            format!(
                "count {} × byteStride {} is too large to decode",
                c.count, c.stride
            )
        })?;
    let mut out = match c.mode.as_str() {
        "ATTRIBUTES" => {
            if c.stride == 0 || c.stride > 256 || c.stride % 4 != 0 {
                return Err(format!(
                    "ATTRIBUTES byteStride {}; expected a multiple of 4 up to 256",
                    c.stride
                ));
            }
            let mut out = vec![0u8; total];
            decode_attributes(&mut out, c.stride, data)?;
            out
        }
        "TRIANGLES" => {
            if c.stride != 2 && c.stride != 4 {
                return Err(format!(
                    "TRIANGLES byteStride {}; expected 2 or 4",
                    c.stride
                ));
            }
            if c.count % 3 != 0 {
                return Err(format!(
                    "TRIANGLES count {} is not a multiple of 3",
                    c.count
                ));
            }
            let mut idx = vec![0u32; c.count];
            meshopt_rs::index::buffer::decode_index_buffer(&mut idx, data)
                .map_err(|e| format!("the index stream does not decode ({e:?})"))?;
            let mut out = Vec::with_capacity(total);
            for i in idx {
                if c.stride == 2 {
                    out.extend_from_slice(&(i as u16).to_le_bytes());
                } else {
                    out.extend_from_slice(&i.to_le_bytes());
                }
            }
            out
        }
        "INDICES" => {
            return Err(
                "mode INDICES (index sequences of non-triangle primitives) is not supported".into(),
            )
        }
        other => {
            return Err(format!(
                "mode `{other}`; expected ATTRIBUTES, TRIANGLES or INDICES"
            ))
        }
    };
    match c.filter.as_str() {
        "NONE" => {}
        "EXPONENTIAL" => {
            if c.stride % 4 != 0 {
                return Err(format!("EXPONENTIAL filter with byteStride {}", c.stride));
            }
            let mut words: Vec<u32> = out
                .chunks_exact(4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            meshopt_rs::vertex::filter::decode_filter_exp(&mut words);
            out = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        }
        "OCTAHEDRAL" => match c.stride {
            4 => {
                let mut v: Vec<[u8; 4]> = out
                    .chunks_exact(4)
                    .map(|b| [b[0], b[1], b[2], b[3]])
                    .collect();
                meshopt_rs::vertex::filter::decode_filter_oct_8(&mut v);
                out = v.concat();
            }
            8 => {
                let mut v: Vec<[u16; 4]> = out
                    .chunks_exact(8)
                    .map(|b| [0, 1, 2, 3].map(|k| u16::from_le_bytes([b[2 * k], b[2 * k + 1]])))
                    .collect();
                meshopt_rs::vertex::filter::decode_filter_oct_16(&mut v);
                out = v.iter().flatten().flat_map(|x| x.to_le_bytes()).collect();
            }
            s => {
                return Err(format!(
                    "OCTAHEDRAL filter with byteStride {s}; expected 4 or 8"
                ))
            }
        },
        "QUATERNION" => {
            return Err("filter QUATERNION (rotations) is not supported for geometry".into())
        }
        other => {
            return Err(format!(
                "filter `{other}`; expected NONE, OCTAHEDRAL, QUATERNION or EXPONENTIAL"
            ))
        }
    }
    Ok(out)
}

/// The vertex decoder is generic over the element type (its size is the stride): one
/// instantiation per valid stride.
fn decode_attributes(out: &mut [u8], stride: usize, data: &[u8]) -> Result<(), String> {
    fn run<const N: usize>(out: &mut [u8], data: &[u8]) -> Result<(), String> {
        let mut v = vec![[0u8; N]; out.len() / N];
        meshopt_rs::vertex::buffer::decode_vertex_buffer(&mut v, data)
            .map_err(|e| format!("the vertex stream does not decode ({e:?})"))?;
        for (dst, src) in out.chunks_exact_mut(N).zip(&v) {
            dst.copy_from_slice(src);
        }
        Ok(())
    }
    macro_rules! strides {
        ($($n:literal)*) => {
            match stride {
                $($n => run::<$n>(out, data),)*
                s => Err(format!("ATTRIBUTES byteStride {s}; expected a multiple of 4 up to 256")),
            }
        };
    }
    strides!(4 8 12 16 20 24 28 32 36 40 44 48 52 56 60 64 68 72 76 80 84 88 92 96 100 104 108
        112 116 120 124 128 132 136 140 144 148 152 156 160 164 168 172 176 180 184 188 192 196
        200 204 208 212 216 220 224 228 232 236 240 244 248 252 256)
}

/// Encodes a vertex stream (tests and fixtures): `data` holds `data.len() / N` elements.
pub fn encode_attributes<const N: usize>(elements: &[[u8; N]]) -> Vec<u8> {
    let bound = meshopt_rs::vertex::buffer::encode_vertex_buffer_bound(elements.len(), N);
    let mut buf = vec![0u8; bound];
    let n = meshopt_rs::vertex::buffer::encode_vertex_buffer(
        &mut buf,
        elements,
        meshopt_rs::vertex::VertexEncodingVersion::default(),
    )
    .unwrap_or(0);
    buf.truncate(n);
    buf
}

/// Encodes triangle-list indices (tests and fixtures).
pub fn encode_triangles(indices: &[u32], n_vertices: usize) -> Vec<u8> {
    let bound = meshopt_rs::index::buffer::encode_index_buffer_bound(indices.len(), n_vertices);
    let mut buf = vec![0u8; bound];
    let n = meshopt_rs::index::buffer::encode_index_buffer(
        &mut buf,
        indices,
        meshopt_rs::index::IndexEncodingVersion::default(),
    )
    .unwrap_or(0);
    buf.truncate(n);
    buf
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attributes_and_triangles_round_trip() {
        let v: Vec<[u8; 8]> = (0..40u8)
            .map(|i| [i, 2 * i, 3, 0, 255 - i, 7, i, 1])
            .collect();
        let enc = encode_attributes(&v);
        let c = Compressed {
            count: v.len(),
            stride: 8,
            mode: "ATTRIBUTES".into(),
            filter: "NONE".into(),
        };
        assert_eq!(decode(&c, &enc).unwrap(), v.concat());
        let idx: Vec<u32> = vec![0, 1, 2, 2, 1, 3, 3, 1, 4];
        let enc = encode_triangles(&idx, 5);
        let c = Compressed {
            count: 9,
            stride: 2,
            mode: "TRIANGLES".into(),
            filter: "NONE".into(),
        };
        let d = decode(&c, &enc).unwrap();
        let back: Vec<u32> = d
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]) as u32)
            .collect();
        assert_eq!(back, idx);
        // Garbage is an error, never a panic.
        assert!(decode(&c, &[1, 2, 3]).is_err());
        let c = Compressed {
            count: 4,
            stride: 12,
            mode: "ATTRIBUTES".into(),
            filter: "NONE".into(),
        };
        assert!(decode(&c, &[0xa0; 5]).is_err());
    }
}
