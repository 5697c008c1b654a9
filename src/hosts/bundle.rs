//! A checkpoint as it travels to a host: the files an agent is loaded from
//! ([`learner::agents::checkpoint_files`]) in one byte string, named by its SHA3-256 hash.
//! The encoding is canonical (files sorted by name), so the hash names the contents. What
//! arrives from the network is checked before anything is written: file names are plain
//! names (no folders, no leading dot), sizes fit the message, nothing is left over.

use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};

const MAGIC: &[u8; 12] = b"QPHILBUNDLE1";

/// At most this many files in a bundle.
pub const MAX_FILES: usize = 64;

/// A checkpoint's files, sorted by name.
#[derive(Clone, Debug, PartialEq)]
pub struct Bundle {
    pub files: Vec<(String, Vec<u8>)>,
}

impl Bundle {
    /// The checkpoint files of run folder `dir`.
    pub fn read(dir: &Path) -> Result<Bundle> {
        let names = learner::agents::checkpoint_files(dir).map_err(anyhow::Error::msg)?;
        let mut files = Vec::new();
        for name in names {
            let path = dir.join(&name);
            files.push((name, std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?));
        }
        files.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Bundle { files })
    }

    /// The canonical byte string.
    pub fn encode(&self) -> Vec<u8> {
        let size: usize = self.files.iter().map(|(n, b)| 10 + n.len() + b.len()).sum();
        let mut out = Vec::with_capacity(MAGIC.len() + 4 + size);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(self.files.len() as u32).to_le_bytes());
        for (name, bytes) in &self.files {
            out.extend_from_slice(&(name.len() as u16).to_le_bytes());
            out.extend_from_slice(name.as_bytes());
            out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
            out.extend_from_slice(bytes);
        }
        out
    }

    /// The content hash: SHA3-256 of [`Bundle::encode`], hex.
    pub fn hash(&self) -> String {
        super::hex_sha3(&self.encode())
    }

    /// Reads a byte string written by [`Bundle::encode`].
    pub fn decode(bytes: &[u8]) -> Result<Bundle> {
        let mut at = 0usize;
        let mut take = |n: usize, what: &str| -> Result<&[u8]> {
            let end = at.checked_add(n).filter(|&e| e <= bytes.len()).ok_or_else(|| {
                anyhow!("checkpoint bundle: {what} runs past the end ({} bytes at {at}, {} in all)", n, bytes.len())
            })?;
            let s = &bytes[at..end];
            at = end;
            Ok(s)
        };
        if take(MAGIC.len(), "the header")? != MAGIC {
            bail!("not a qphil checkpoint bundle (no {} header)", String::from_utf8_lossy(MAGIC));
        }
        let count = u32::from_le_bytes(take(4, "the file count")?.try_into().unwrap()) as usize;
        if count == 0 || count > MAX_FILES {
            bail!("checkpoint bundle: {count} files (expected 1 to {MAX_FILES})");
        }
        let mut files: Vec<(String, Vec<u8>)> = Vec::with_capacity(count);
        for _ in 0..count {
            let len = u16::from_le_bytes(take(2, "a name length")?.try_into().unwrap()) as usize;
            let name = std::str::from_utf8(take(len, "a name")?)
                .map_err(|_| anyhow!("checkpoint bundle: a file name is not UTF-8"))?
                .to_string();
            check_name(&name)?;
            if let Some((last, _)) = files.last() {
                if *last >= name {
                    bail!("checkpoint bundle: file `{name}` out of order or repeated");
                }
            }
            let size = u64::from_le_bytes(take(8, "a file size")?.try_into().unwrap());
            let size = usize::try_from(size).map_err(|_| anyhow!("checkpoint bundle: `{name}` is {size} bytes"))?;
            let data = take(size, &format!("file `{name}`"))?.to_vec();
            files.push((name, data));
        }
        if at != bytes.len() {
            bail!("checkpoint bundle: {} bytes after the last file", bytes.len() - at);
        }
        Ok(Bundle { files })
    }

    /// Writes the files into folder `dir` (created, or replaced whole): into a temporary
    /// folder beside it first, renamed into place, so `dir` is never half written.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let parent = dir.parent().ok_or_else(|| anyhow!("{} has no parent folder", dir.display()))?;
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
        let tmp = parent.join(format!(
            ".{}.tmp-{}",
            dir.file_name().map(|n| n.to_string_lossy()).unwrap_or_default(),
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        for (name, bytes) in &self.files {
            check_name(name)?;
            let path = tmp.join(name);
            std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
        }
        let _ = std::fs::remove_dir_all(dir);
        std::fs::rename(&tmp, dir).with_context(|| format!("renaming {} to {}", tmp.display(), dir.display()))
    }
}

/// A file name a bundle may carry: 1-64 ASCII letters, digits, `.`, `_` or `-`, not starting
/// with a dot (no folders, no `..`, no hidden files).
fn check_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && !name.starts_with('.')
        && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'.' || b == b'_' || b == b'-');
    if !ok {
        bail!("checkpoint bundle: `{}` is not a plain file name", name.escape_debug());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bundle() -> Bundle {
        Bundle { files: vec![("a.safetensors".into(), vec![1, 2, 3]), ("config.toml".into(), b"x = 1".to_vec())] }
    }

    #[test]
    fn a_bundle_reads_back_and_its_hash_names_its_contents() {
        let b = bundle();
        assert_eq!(Bundle::decode(&b.encode()).unwrap(), b);
        let mut c = b.clone();
        c.files[0].1[0] = 9;
        assert_ne!(b.hash(), c.hash());
        assert_eq!(b.hash(), bundle().hash());
        assert_eq!(b.hash().len(), 64);
    }

    #[test]
    fn malformed_bundles_are_refused_with_a_reason() {
        let good = bundle().encode();
        for cut in [0, 5, 12, 16, 20, good.len() - 1] {
            let e = Bundle::decode(&good[..cut]).unwrap_err().to_string();
            assert!(e.contains("bundle") || e.contains("header"), "{e}");
        }
        let mut extra = good.clone();
        extra.push(0);
        assert!(Bundle::decode(&extra).unwrap_err().to_string().contains("after the last file"));
        for name in ["../x", ".hidden", "a/b", ""] {
            let b = Bundle { files: vec![(name.into(), vec![])] };
            let e = Bundle::decode(&b.encode()).unwrap_err().to_string();
            assert!(e.contains("plain file name"), "{name}: {e}");
        }
        let twice = Bundle { files: vec![("a".into(), vec![]), ("a".into(), vec![])] };
        assert!(Bundle::decode(&twice.encode()).unwrap_err().to_string().contains("repeated"));
        let mut huge = bundle().encode();
        let at = 12 + 4 + 2 + "a.safetensors".len();
        huge[at..at + 8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(Bundle::decode(&huge).unwrap_err().to_string().contains("runs past the end"));
    }

    #[test]
    fn writing_replaces_the_folder_whole() {
        let dir = std::env::temp_dir().join(format!("qphil-bundle-{}", std::process::id())).join("ck");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("stale.txt"), "old").unwrap();
        bundle().write(&dir).unwrap();
        let mut names: Vec<String> =
            std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into()).collect();
        names.sort();
        assert_eq!(names, ["a.safetensors", "config.toml"]);
        std::fs::remove_dir_all(dir.parent().unwrap()).unwrap();
    }
}
