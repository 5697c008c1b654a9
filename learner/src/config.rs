//! Agent settings as TOML: every agent's config is one serde struct (missing keys keep the
//! defaults, unknown keys are refused), printed by `--print-config` with a one-line comment
//! above each key.
//!
//! Knobs added after checkpoints were first written are left out of the serialised settings
//! while they hold their default ([`hide`]), so the checkpoints and stamps of existing runs
//! keep their bytes and `--resume` still recognises them; `--print-config` shows them all
//! ([`with_every_key`]).

use std::cell::Cell;

thread_local! {
    static EVERY_KEY: Cell<bool> = const { Cell::new(false) };
}

/// For `skip_serializing_if`: true (leave the key out) when the knob holds its default and
/// no caller asked for every key.
pub fn hide(is_default: bool) -> bool {
    is_default && !EVERY_KEY.with(Cell::get)
}

/// `standardize`, the knob every agent has (on by default): for `skip_serializing_if`.
pub fn hide_standardize(v: &bool) -> bool {
    hide(*v)
}

/// `standardize`'s default, for a checkpoint's settings written before the knob existed.
pub fn standardize_default() -> bool {
    true
}

/// Runs `f` with every knob serialised, defaults included.
pub fn with_every_key<R>(f: impl FnOnce() -> R) -> R {
    let before = EVERY_KEY.with(|k| k.replace(true));
    let out = f();
    EVERY_KEY.with(|k| k.set(before));
    out
}

/// Reads a settings file's `text` over `defaults` (a full settings struct): each key given
/// replaces the default's, section by section; missing keys keep the defaults; unknown keys
/// and wrong types are refused with the section named.
pub fn read_over_defaults<T: serde::Serialize + serde::de::DeserializeOwned>(
    defaults: &T,
    text: &str,
) -> Result<T, String> {
    let full = with_every_key(|| toml::to_string(defaults).expect("settings serialise"));
    let mut all: toml::Table = toml::from_str(&full).expect("serialised settings parse");
    let given: toml::Table = toml::from_str(text).map_err(|e| format!("config: {e}"))?;
    merge(&mut all, given);
    T::deserialize(toml::Value::Table(all)).map_err(|e| format!("config: {e}"))
}

/// Puts every key of `over` into `base`, section by section.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// `toml` with each key's one-line comment from `docs` (key, comment) above it: what
/// `--print-config` prints for a settings struct with a flat `DOCS` table.
pub fn documented(toml: &str, docs: &[(&str, &str)]) -> String {
    let docs: Vec<(String, &str)> = docs.iter().map(|&(k, v)| (k.to_string(), v)).collect();
    annotate(toml, &docs).0
}

/// `toml` (as `toml::to_string` writes it: `[section.sub]` headers, then `key = value`
/// lines) with `# comment` lines above each key whose dotted path (`section.sub.key`) `docs`
/// describes. Returns the text and the keys `docs` does not describe.
pub fn annotate(toml: &str, docs: &[(String, &str)]) -> (String, Vec<String>) {
    let (mut out, mut missing, mut section) = (String::new(), Vec::new(), String::new());
    for line in toml.lines() {
        let t = line.trim();
        if let Some(name) = t.strip_prefix('[').and_then(|r| r.strip_suffix(']')) {
            section = name.trim().to_string();
        } else if let Some((key, _)) = t.split_once('=').filter(|_| !t.starts_with('#')) {
            let path = if section.is_empty() { key.trim().to_string() } else { format!("{section}.{}", key.trim()) };
            match docs.iter().find(|(p, _)| *p == path) {
                Some((_, doc)) => {
                    out.push_str("# ");
                    out.push_str(doc);
                    out.push('\n');
                }
                None => missing.push(path),
            }
        }
        out.push_str(line);
        out.push('\n');
    }
    (out, missing)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn comments_go_above_their_keys_and_undocumented_keys_are_named() {
        let docs = [("a".to_string(), "the a"), ("s.b".to_string(), "the b")];
        let (text, missing) = annotate("a = 1\n\n[s]\nb = 2\nc = 3\n", &docs);
        assert_eq!(text, "# the a\na = 1\n\n[s]\n# the b\nb = 2\nc = 3\n");
        assert_eq!(missing, vec!["s.c".to_string()]);
        assert!(hide(true) && !hide(false));
        assert!(!with_every_key(|| hide(true)));
        assert!(hide(true), "the flag is restored");
    }
}
