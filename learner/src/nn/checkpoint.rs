//! Checkpoints in the safetensors format: an 8-byte little-endian header length, a JSON
//! header (`{"name": {"dtype": "F32", "shape": [...], "data_offsets": [begin, end]}, ...,
//! "__metadata__": {"config": "<JSON>"}}`, padded with spaces to 8 bytes), then the data.
//! PyTorch reads the files with `safetensors.torch.load_file`. Loading checks every tensor's
//! name, dtype and shape against what the model expects, and that the file is whole.

use std::collections::BTreeMap;

use serde_json::{json, Value};

/// One named f32 tensor, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint is truncated or not safetensors: {0}")]
    Corrupt(String),
    #[error("checkpoint tensor `{name}`: {message}")]
    Tensor { name: String, message: String },
    #[error("checkpoint config: {0}")]
    Config(String),
}

/// Serialises `tensors` with `config` stored as JSON text under the metadata key `config`.
pub fn to_bytes(tensors: &[Tensor], config: &Value) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    let mut offset = 0usize;
    for t in tensors {
        assert_eq!(t.shape.iter().product::<usize>(), t.data.len(), "tensor {}: shape and data differ", t.name);
        let end = offset + 4 * t.data.len();
        header.insert(t.name.clone(), json!({"dtype": "F32", "shape": t.shape, "data_offsets": [offset, end]}));
        offset = end;
    }
    header.insert("__metadata__".into(), json!({"config": config.to_string(), "format": "qphil"}));
    let mut h = Value::Object(header).to_string();
    while !(8 + h.len()).is_multiple_of(8) {
        h.push(' ');
    }
    let mut out = Vec::with_capacity(8 + h.len() + offset);
    out.extend_from_slice(&(h.len() as u64).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    for t in tensors {
        for v in &t.data {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Parses a safetensors file: its tensors (in file order) and its config.
pub fn from_bytes(bytes: &[u8]) -> Result<(Vec<Tensor>, Value), CheckpointError> {
    let corrupt = |m: String| CheckpointError::Corrupt(m);
    if bytes.len() < 8 {
        return Err(corrupt(format!("{} bytes, shorter than the 8-byte header length", bytes.len())));
    }
    let hlen = u64::from_le_bytes(bytes[..8].try_into().unwrap());
    let header = usize::try_from(hlen)
        .ok()
        .and_then(|h| bytes[8..].get(..h))
        .ok_or_else(|| corrupt(format!("the header claims {hlen} bytes, the file has {}", bytes.len())))?;
    let hlen = header.len();
    let header: Value = serde_json::from_slice(header).map_err(|e| corrupt(format!("header is not JSON: {e}")))?;
    let obj = header.as_object().ok_or_else(|| corrupt("header is not a JSON object".into()))?;
    let data = &bytes[8 + hlen..];
    let config = match obj.get("__metadata__").and_then(|m| m.get("config")).and_then(|c| c.as_str()) {
        Some(c) => serde_json::from_str(c).map_err(|e| CheckpointError::Config(format!("not JSON: {e}")))?,
        None => Value::Null,
    };
    let mut tensors: Vec<(usize, Tensor)> = Vec::new();
    for (name, info) in obj.iter().filter(|(k, _)| *k != "__metadata__") {
        let terr = |m: String| CheckpointError::Tensor { name: name.clone(), message: m };
        let dtype = info.get("dtype").and_then(|d| d.as_str()).unwrap_or("?");
        if dtype != "F32" {
            return Err(terr(format!("dtype {dtype}, expected F32")));
        }
        let shape: Vec<usize> = info
            .get("shape")
            .and_then(|s| s.as_array())
            .ok_or_else(|| terr("no shape".into()))?
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize).ok_or_else(|| terr("bad shape".into())))
            .collect::<Result<_, _>>()?;
        let offs = info.get("data_offsets").and_then(|o| o.as_array()).ok_or_else(|| terr("no data_offsets".into()))?;
        let (b, e) = match (offs.first().and_then(|v| v.as_u64()), offs.get(1).and_then(|v| v.as_u64())) {
            (Some(b), Some(e)) if b <= e => (b as usize, e as usize),
            _ => return Err(terr("bad data_offsets".into())),
        };
        let bytes_needed = shape.iter().try_fold(4usize, |n, &d| n.checked_mul(d));
        if bytes_needed != Some(e - b) {
            let needed = bytes_needed.map_or("more than memory can hold".to_string(), |k| k.to_string());
            return Err(terr(format!("{} bytes for shape {shape:?} of F32 ({needed} needed)", e - b)));
        }
        let raw = data.get(b..e).ok_or_else(|| {
            corrupt(format!("tensor `{name}` runs past the end of the file (bytes {b}..{e} of {})", data.len()))
        })?;
        let values = raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        tensors.push((b, Tensor { name: name.clone(), shape, data: values }));
    }
    tensors.sort_by_key(|t| t.0);
    Ok((tensors.into_iter().map(|t| t.1).collect(), config))
}

/// Checks that `tensors` are exactly `expected` (name -> shape) and returns them by name.
pub fn expect_tensors(
    tensors: Vec<Tensor>,
    expected: &[(String, Vec<usize>)],
) -> Result<BTreeMap<String, Tensor>, CheckpointError> {
    let mut by_name: BTreeMap<String, Tensor> = tensors.into_iter().map(|t| (t.name.clone(), t)).collect();
    let mut out = BTreeMap::new();
    for (name, shape) in expected {
        let t = by_name
            .remove(name)
            .ok_or_else(|| CheckpointError::Tensor { name: name.clone(), message: "missing".into() })?;
        if &t.shape != shape {
            return Err(CheckpointError::Tensor {
                name: name.clone(),
                message: format!("shape {:?}, the model expects {shape:?}", t.shape),
            });
        }
        out.insert(name.clone(), t);
    }
    if let Some(extra) = by_name.keys().next() {
        return Err(CheckpointError::Tensor { name: extra.clone(), message: "not a tensor of this model".into() });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    // Found by fuzzing (fuzz/regressions/checkpoint): a header length past the file, and a
    // shape whose size overflows, are refused by name instead of wrapping around.
    #[test]
    fn lengths_past_memory_are_refused() {
        let mut b = u64::MAX.to_le_bytes().to_vec();
        b.extend_from_slice(b"{}");
        let e = from_bytes(&b).unwrap_err().to_string();
        assert!(e.contains("the header claims 18446744073709551615 bytes"), "{e}");
        let h = r#"{"w":{"dtype":"F32","shape":[4611686018427387904,4],"data_offsets":[0,0]}}"#;
        let mut b = (h.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(h.as_bytes());
        let e = from_bytes(&b).unwrap_err().to_string();
        assert!(e.contains("tensor `w`") && e.contains("more than memory can hold"), "{e}");
    }
}
