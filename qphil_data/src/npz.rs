//! NumPy `.npy` arrays inside a `.npz` zip archive, written and read without Python.
//!
//! Writing: NPY format 1.0 (header padded to 64 bytes), little-endian, C order, one stored
//! (uncompressed) zip entry per array, as `numpy.savez` does. Reading: stored or deflated
//! entries (`numpy.savez_compressed`), zip64 sizes, the dtypes `<f4`, `<f8`, `<i4`, `<i8`,
//! `|u1`, `|b1` and `<U` (unicode strings, for metadata). Every failure names the entry and
//! what is wrong with it.

use std::io::Write;

/// An array's values.
#[derive(Clone, Debug, PartialEq)]
pub enum NpyData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    U8(Vec<u8>),
    Bool(Vec<bool>),
    /// Unicode strings of at most `width` characters (NumPy `<U{width}`).
    Str {
        width: usize,
        values: Vec<String>,
    },
}

impl NpyData {
    pub fn dtype(&self) -> String {
        match self {
            NpyData::F32(_) => "<f4".into(),
            NpyData::F64(_) => "<f8".into(),
            NpyData::I32(_) => "<i4".into(),
            NpyData::I64(_) => "<i8".into(),
            NpyData::U8(_) => "|u1".into(),
            NpyData::Bool(_) => "|b1".into(),
            NpyData::Str { width, .. } => format!("<U{width}"),
        }
    }
    fn len(&self) -> usize {
        match self {
            NpyData::F32(v) => v.len(),
            NpyData::F64(v) => v.len(),
            NpyData::I32(v) => v.len(),
            NpyData::I64(v) => v.len(),
            NpyData::U8(v) => v.len(),
            NpyData::Bool(v) => v.len(),
            NpyData::Str { values, .. } => values.len(),
        }
    }
}

/// One array: shape and values in C order.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: NpyData,
}

impl NpyArray {
    pub fn f32(shape: Vec<usize>, values: Vec<f32>) -> NpyArray {
        assert_eq!(shape.iter().product::<usize>(), values.len(), "shape and value count differ");
        NpyArray { shape, data: NpyData::F32(values) }
    }
    /// A 0-d unicode string array (read back in NumPy with `.item()`).
    pub fn string(s: &str) -> NpyArray {
        NpyArray { shape: vec![], data: NpyData::Str { width: s.chars().count().max(1), values: vec![s.to_string()] } }
    }
}

/// What is wrong with an `.npz` file or one of its entries.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NpzError {
    #[error("not a .npz (zip) file: {0}")]
    NotZip(String),
    #[error("truncated or corrupt .npz: {0}")]
    Corrupt(String),
    #[error("entry `{entry}`: {message}")]
    Entry { entry: String, message: String },
}

fn entry_err(entry: &str, message: impl Into<String>) -> NpzError {
    NpzError::Entry { entry: entry.to_string(), message: message.into() }
}

fn shape_text(shape: &[usize]) -> String {
    match shape.len() {
        0 => "()".into(),
        1 => format!("({},)", shape[0]),
        _ => format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    }
}

/// Serialises one array in NPY format 1.0.
pub fn npy_bytes(a: &NpyArray) -> Vec<u8> {
    assert_eq!(a.shape.iter().product::<usize>(), a.data.len(), "shape and value count differ");
    let mut header =
        format!("{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}", a.data.dtype(), shape_text(&a.shape));
    // magic (6) + version (2) + header length (2) + header, padded with spaces to 64 bytes, '\n' last.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + a.data.len() * 8);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    match &a.data {
        NpyData::F32(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
        NpyData::F64(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
        NpyData::I32(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
        NpyData::I64(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
        NpyData::U8(v) => out.extend_from_slice(v),
        NpyData::Bool(v) => v.iter().for_each(|&b| out.push(b as u8)),
        NpyData::Str { width, values } => {
            for s in values {
                let mut n = 0;
                for c in s.chars().take(*width) {
                    out.extend_from_slice(&(c as u32).to_le_bytes());
                    n += 1;
                }
                for _ in n..*width {
                    out.extend_from_slice(&0u32.to_le_bytes());
                }
            }
        }
    }
    out
}

/// Writes `arrays` as a `.npz` archive (entries `NAME.npy`, stored).
pub fn write_npz(w: &mut impl Write, arrays: &[(&str, &NpyArray)]) -> std::io::Result<()> {
    let mut offset: u64 = 0;
    let mut central = Vec::new();
    let mut count = 0u16;
    for (name, array) in arrays {
        let data = npy_bytes(array);
        let fname = format!("{name}.npy");
        if data.len() as u64 >= u32::MAX as u64 || offset >= u32::MAX as u64 {
            return Err(std::io::Error::other(format!(
                "entry {fname} too large for a zip without zip64 ({} bytes)",
                data.len()
            )));
        }
        let crc = crc32fast::hash(&data);
        let mut local = Vec::with_capacity(30 + fname.len());
        local.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        local.extend_from_slice(&20u16.to_le_bytes()); // version needed
        local.extend_from_slice(&0u16.to_le_bytes()); // flags
        local.extend_from_slice(&0u16.to_le_bytes()); // stored
        local.extend_from_slice(&0u16.to_le_bytes()); // mod time
        local.extend_from_slice(&0x21u16.to_le_bytes()); // mod date: 1980-01-01
        local.extend_from_slice(&crc.to_le_bytes());
        local.extend_from_slice(&(data.len() as u32).to_le_bytes());
        local.extend_from_slice(&(data.len() as u32).to_le_bytes());
        local.extend_from_slice(&(fname.len() as u16).to_le_bytes());
        local.extend_from_slice(&0u16.to_le_bytes());
        local.extend_from_slice(fname.as_bytes());
        w.write_all(&local)?;
        w.write_all(&data)?;

        central.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        central.extend_from_slice(&20u16.to_le_bytes()); // made by
        central.extend_from_slice(&20u16.to_le_bytes()); // needed
        central.extend_from_slice(&0u16.to_le_bytes());
        central.extend_from_slice(&0u16.to_le_bytes());
        central.extend_from_slice(&0u16.to_le_bytes());
        central.extend_from_slice(&0x21u16.to_le_bytes());
        central.extend_from_slice(&crc.to_le_bytes());
        central.extend_from_slice(&(data.len() as u32).to_le_bytes());
        central.extend_from_slice(&(data.len() as u32).to_le_bytes());
        central.extend_from_slice(&(fname.len() as u16).to_le_bytes());
        central.extend_from_slice(&[0u8; 8]); // extra len, comment len, disk, internal attrs
        central.extend_from_slice(&0u32.to_le_bytes()); // external attrs
        central.extend_from_slice(&(offset as u32).to_le_bytes());
        central.extend_from_slice(fname.as_bytes());
        offset += (local.len() + data.len()) as u64;
        count += 1;
    }
    w.write_all(&central)?;
    let mut end = Vec::with_capacity(22);
    end.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    end.extend_from_slice(&[0u8; 4]);
    end.extend_from_slice(&count.to_le_bytes());
    end.extend_from_slice(&count.to_le_bytes());
    end.extend_from_slice(&(central.len() as u32).to_le_bytes());
    end.extend_from_slice(&(offset as u32).to_le_bytes());
    end.extend_from_slice(&0u16.to_le_bytes());
    w.write_all(&end)
}

/// `len` bytes at offset `at`, if the file has them (offsets come from the file itself, so
/// they may be anything).
fn bytes_at(b: &[u8], at: usize, len: usize) -> Option<&[u8]> {
    b.get(at..at.checked_add(len)?)
}
fn u16_at(b: &[u8], at: usize) -> Option<u16> {
    bytes_at(b, at, 2).map(|s| u16::from_le_bytes([s[0], s[1]]))
}
fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    bytes_at(b, at, 4).map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}
fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    bytes_at(b, at, 8).map(|s| u64::from_le_bytes(s.try_into().unwrap()))
}

/// Deflate expands at most 1032:1; an entry claiming more is not a real archive (a cap on
/// what a directory entry may ask us to allocate).
const MAX_DEFLATE_RATIO: u64 = 1032;

/// Reads every array of a `.npz` archive, in the archive's order, keyed by entry name
/// without `.npy`.
pub fn read_npz(bytes: &[u8]) -> Result<Vec<(String, NpyArray)>, NpzError> {
    if bytes.len() < 22 || &bytes[..4] != b"PK\x03\x04" && &bytes[..4] != b"PK\x05\x06" {
        return Err(NpzError::NotZip(format!("{} bytes, no zip signature at the start", bytes.len())));
    }
    let search_from = bytes.len().saturating_sub(22 + 65_535);
    let eocd = (search_from..=bytes.len() - 22)
        .rev()
        .find(|&i| u32_at(bytes, i) == Some(0x0605_4b50))
        .ok_or_else(|| NpzError::Corrupt("no end-of-central-directory record (the file is cut short?)".into()))?;
    let corrupt = |m: &str| NpzError::Corrupt(m.to_string());
    let mut entries = u16_at(bytes, eocd + 10).ok_or_else(|| corrupt("short end record"))? as u64;
    let mut cd_offset = u32_at(bytes, eocd + 16).ok_or_else(|| corrupt("short end record"))? as u64;
    if cd_offset == u32::MAX as u64 || entries == u16::MAX as u64 {
        // zip64 end record, located by the locator just before the end record.
        let loc = eocd
            .checked_sub(20)
            .filter(|&l| u32_at(bytes, l) == Some(0x0706_4b50))
            .ok_or_else(|| corrupt("zip64 locator missing"))?;
        let rec = u64_at(bytes, loc + 8).ok_or_else(|| corrupt("zip64 locator short"))? as usize;
        if u32_at(bytes, rec) != Some(0x0606_4b50) {
            return Err(corrupt("zip64 end record missing"));
        }
        entries = u64_at(bytes, rec + 32).ok_or_else(|| corrupt("zip64 end record short"))?;
        cd_offset = u64_at(bytes, rec + 48).ok_or_else(|| corrupt("zip64 end record short"))?;
    }
    let mut p = cd_offset as usize;
    let mut out = Vec::new();
    for _ in 0..entries {
        if u32_at(bytes, p) != Some(0x0201_4b50) {
            return Err(corrupt("central directory entry missing (the file is cut short or overwritten?)"));
        }
        let field = |off: usize| u32_at(bytes, p + off).ok_or_else(|| corrupt("central directory cut short"));
        let method = u16_at(bytes, p + 10).ok_or_else(|| corrupt("central directory cut short"))?;
        let crc = field(16)?;
        let mut csize = field(20)? as u64;
        let mut usize_ = field(24)? as u64;
        let name_len = u16_at(bytes, p + 28).unwrap_or(0) as usize;
        let extra_len = u16_at(bytes, p + 30).unwrap_or(0) as usize;
        let comment_len = u16_at(bytes, p + 32).unwrap_or(0) as usize;
        let mut local = field(42)? as u64;
        let name_bytes = bytes_at(bytes, p + 46, name_len).ok_or_else(|| corrupt("central directory cut short"))?;
        let name = String::from_utf8_lossy(name_bytes).into_owned();
        // zip64 extra field: the values that are 0xFFFFFFFF above, in order.
        let extra = bytes_at(bytes, p + 46 + name_len, extra_len).unwrap_or(&[]);
        let mut e = 0;
        while e + 4 <= extra.len() {
            let id = u16::from_le_bytes([extra[e], extra[e + 1]]);
            let len = u16::from_le_bytes([extra[e + 2], extra[e + 3]]) as usize;
            if id == 1 {
                let mut q = e + 4;
                for v in [&mut usize_, &mut csize, &mut local] {
                    if *v == u32::MAX as u64 {
                        *v = u64_at(extra, q).ok_or_else(|| entry_err(&name, "zip64 field cut short"))?;
                        q += 8;
                    }
                }
            }
            e += 4 + len;
        }
        p += 46 + name_len + extra_len + comment_len;

        let lh = local as usize;
        if u32_at(bytes, lh) != Some(0x0403_4b50) {
            return Err(entry_err(&name, "local header missing"));
        }
        // The signature was read at `lh`, so `lh` is within the file and these sums fit.
        let data_at =
            lh + 30 + u16_at(bytes, lh + 26).unwrap_or(0) as usize + u16_at(bytes, lh + 28).unwrap_or(0) as usize;
        let raw = bytes_at(bytes, data_at, usize::try_from(csize).unwrap_or(usize::MAX)).ok_or_else(|| {
            entry_err(
                &name,
                format!(
                    "its {csize} bytes run past the end of the file ({} bytes): the file is truncated",
                    bytes.len()
                ),
            )
        })?;
        let data = match method {
            0 if usize_ == csize => raw.to_vec(),
            0 => {
                return Err(entry_err(
                    &name,
                    format!("stored (uncompressed) as {csize} bytes, the directory says {usize_}"),
                ))
            }
            8 if usize_ > csize.saturating_mul(MAX_DEFLATE_RATIO).saturating_add(64) => {
                return Err(entry_err(
                    &name,
                    format!("{csize} deflated bytes cannot hold the {usize_} bytes the directory claims"),
                ))
            }
            8 => miniz_oxide::inflate::decompress_to_vec_with_limit(raw, usize_ as usize).map_err(|e| {
                entry_err(&name, format!("deflate data is corrupt or longer than the directory says: {e:?}"))
            })?,
            m => return Err(entry_err(&name, format!("unsupported zip compression method {m}"))),
        };
        if data.len() as u64 != usize_ {
            return Err(entry_err(
                &name,
                format!("{} bytes after decompression, the directory says {usize_}", data.len()),
            ));
        }
        if crc32fast::hash(&data) != crc {
            return Err(entry_err(&name, "checksum mismatch: the data is corrupt"));
        }
        let key = name.strip_suffix(".npy").unwrap_or(&name).to_string();
        let array = parse_npy(&data).map_err(|m| entry_err(&name, m))?;
        out.push((key, array));
    }
    Ok(out)
}

/// Parses one `.npy` payload.
pub fn parse_npy(b: &[u8]) -> Result<NpyArray, String> {
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err("not an .npy array (no \\x93NUMPY magic)".into());
    }
    let (hlen, hstart) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 => (u32_at(b, 8).ok_or("header cut short")? as usize, 12),
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = std::str::from_utf8(b.get(hstart..hstart + hlen).ok_or("header cut short")?)
        .map_err(|_| "header is not text")?;
    let value_of = |key: &str| -> Result<&str, String> {
        let k = format!("'{key}':");
        let at = header.find(&k).ok_or(format!("header has no '{key}'"))? + k.len();
        Ok(header[at..].trim_start())
    };
    let descr = value_of("descr")?;
    let descr = descr.strip_prefix('\'').and_then(|d| d.split('\'').next()).ok_or("bad 'descr'")?;
    if value_of("fortran_order")?.starts_with("True") {
        return Err("Fortran-order arrays are not supported".into());
    }
    let shape_txt = value_of("shape")?;
    let shape_txt = shape_txt.strip_prefix('(').and_then(|s| s.split(')').next()).ok_or("bad 'shape'")?;
    let shape: Vec<usize> = shape_txt
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape entry {s:?}")))
        .collect::<Result<_, _>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .ok_or_else(|| format!("shape {} has more elements than memory can hold", shape_text(&shape)))?;
    let body = &b[hstart + hlen..];
    let need = |size: usize| -> Result<&[u8], String> {
        let bytes = n.checked_mul(size);
        bytes.and_then(|k| body.get(..k)).ok_or(format!(
            "{} bytes of data, shape {} of {descr} needs {}",
            body.len(),
            shape_text(&shape),
            bytes.map_or("more than memory can hold".to_string(), |k| k.to_string())
        ))
    };
    let data = match descr {
        "<f4" => NpyData::F32(need(4)?.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()),
        "<f8" => NpyData::F64(need(8)?.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()),
        "<i4" => NpyData::I32(need(4)?.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap())).collect()),
        "<i8" => NpyData::I64(need(8)?.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()),
        "|u1" => NpyData::U8(need(1)?.to_vec()),
        "|b1" => NpyData::Bool(need(1)?.iter().map(|&x| x != 0).collect()),
        d if d.starts_with("<U") => {
            // Width 0 holds no characters (and would let a shape ask for any number of
            // empty strings without a byte of data).
            let width: usize = d[2..].parse().ok().filter(|&w| w > 0).ok_or_else(|| format!("bad string dtype {d}"))?;
            let raw = need(width.checked_mul(4).ok_or_else(|| format!("bad string dtype {d}"))?)?;
            let values = raw
                .chunks_exact(4 * width)
                .map(|s| {
                    s.chunks_exact(4)
                        .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
                        .take_while(|&c| c != 0)
                        .filter_map(char::from_u32)
                        .collect()
                })
                .collect();
            NpyData::Str { width, values }
        }
        d => return Err(format!("unsupported dtype {d} (big-endian or exotic)")),
    };
    Ok(NpyArray { shape, data })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy_with_header(header: &str, body: &[u8]) -> Vec<u8> {
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend_from_slice(&(header.len() as u16).to_le_bytes());
        b.extend_from_slice(header.as_bytes());
        b.extend_from_slice(body);
        b
    }

    // Found by fuzzing (fuzz/regressions/npy): sizes that overflow are refused, not wrapped.
    #[test]
    fn sizes_past_memory_are_refused() {
        let wide = npy_with_header("{'descr': '<U9750213142702223814', 'fortran_order': False, 'shape': (), }", b"x");
        assert!(parse_npy(&wide).unwrap_err().contains("bad string dtype"));
        let zero = npy_with_header("{'descr': '<U0', 'fortran_order': False, 'shape': (1000000000000,), }", b"");
        assert!(parse_npy(&zero).unwrap_err().contains("bad string dtype <U0"));
        let big =
            npy_with_header("{'descr': '<f4', 'fortran_order': False, 'shape': (4294967296, 4294967297), }", &[0; 64]);
        assert!(parse_npy(&big).unwrap_err().contains("more elements than memory can hold"));
        let just =
            npy_with_header("{'descr': '<f8', 'fortran_order': False, 'shape': (2305843009213693952,), }", &[0; 64]);
        assert!(parse_npy(&just).unwrap_err().contains("more than memory can hold"));
    }

    #[test]
    fn an_entry_claiming_more_than_deflate_can_hold_is_refused() {
        let a = NpyArray::f32(vec![4], vec![1.0; 4]);
        let mut zip = Vec::new();
        write_npz(&mut zip, &[("a", &a)]).unwrap();
        // Point the central directory's uncompressed size at 4 GiB - 1 (method stays stored).
        let cd = (0..zip.len() - 4).rev().find(|&i| zip[i..i + 4] == [0x50, 0x4b, 0x01, 0x02]).unwrap();
        zip[cd + 24..cd + 28].copy_from_slice(&0xffff_fffeu32.to_le_bytes());
        let err = read_npz(&zip).unwrap_err().to_string();
        assert!(err.contains("stored (uncompressed)") && err.contains("4294967294"), "{err}");
    }
}
