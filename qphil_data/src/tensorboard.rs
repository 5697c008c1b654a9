//! TensorBoard event files: a run's `metrics.csv` as scalar summaries, so `tensorboard
//! --logdir RUN` (and `wandb.init(sync_tensorboard=True)`) show the training curves.
//!
//! The format: a sequence of TFRecords (u64 little-endian length, the masked CRC32C of those 8
//! bytes, the data, the masked CRC32C of the data), each holding one `Event` protobuf:
//! `wall_time` (field 1, double), `step` (2, int64), then `file_version` (3, the first record
//! only) or a `summary` (5) of `value`s (1), each a `tag` (1, string) and a `simple_value`
//! (2, float). The tag of a row is `STAGE/METRIC` (`landmark_policy/value/loss`).

use std::path::Path;

/// The event file's name in a run folder (TensorBoard reads any name holding `tfevents`).
pub const EVENTS_FILE: &str = "events.out.tfevents.qphil";

/// CRC32C (Castagnoli, reflected polynomial 0x82F63B78), as TFRecord frames use it.
pub fn crc32c(bytes: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 { (c >> 1) ^ 0x82F6_3B78 } else { c >> 1 };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut crc = !0u32;
    for &b in bytes {
        crc = TABLE[((crc ^ b as u32) & 0xFF) as usize] ^ (crc >> 8);
    }
    !crc
}

fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn bytes_field(field: u32, bytes: &[u8], out: &mut Vec<u8>) {
    varint(((field << 3) | 2) as u64, out);
    varint(bytes.len() as u64, out);
    out.extend_from_slice(bytes);
}

fn event_head(wall_time: f64, step: i64, out: &mut Vec<u8>) {
    out.push((1 << 3) | 1);
    out.extend_from_slice(&wall_time.to_le_bytes());
    out.push(2 << 3);
    varint(step as u64, out);
}

fn record(data: &[u8], out: &mut Vec<u8>) {
    let len = (data.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
}

/// An event file of scalars `(tag, step, value)`, all stamped `wall_time` (seconds since the
/// Unix epoch).
pub fn event_file(scalars: &[(String, i64, f32)], wall_time: f64) -> Vec<u8> {
    let mut out = Vec::new();
    let mut event = Vec::new();
    event_head(wall_time, 0, &mut event);
    bytes_field(3, b"brain.Event:2", &mut event);
    record(&event, &mut out);
    for (tag, step, value) in scalars {
        let mut v = Vec::new();
        bytes_field(1, tag.as_bytes(), &mut v);
        v.push((2 << 3) | 5);
        v.extend_from_slice(&value.to_le_bytes());
        let mut summary = Vec::new();
        bytes_field(1, &v, &mut summary);
        event.clear();
        event_head(wall_time, *step, &mut event);
        bytes_field(5, &summary, &mut event);
        record(&event, &mut out);
    }
    out
}

/// The scalars of a `metrics.csv` text (`crate::metrics`): tag `STAGE/METRIC`. Rows that
/// do not parse are skipped (the CSV is qphil's own).
pub fn scalars_of_metrics_csv(text: &str) -> Vec<(String, i64, f32)> {
    crate::metrics::rows(text)
        .flatten()
        .map(|r| (format!("{}/{}", r.stage, r.metric), r.step as i64, r.value as f32))
        .collect()
}

/// Writes `dir/`[`EVENTS_FILE`] whole (temporary name, rename) from `csv`, the text of the
/// run's `metrics.csv` just written.
pub fn write_run_events(dir: &Path, csv: &str) -> Result<(), String> {
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
    crate::files::save_atomically(&dir.join(EVENTS_FILE), &event_file(&scalars_of_metrics_csv(csv), now))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_published_check_value() {
        // The CRC-32C check value of "123456789" (RFC 3720, appendix B.4).
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
    }

    #[test]
    fn records_frame_their_events() {
        let bytes = event_file(&[("a/b".into(), 7, 1.5)], 1.0);
        let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()), masked_crc(&bytes[..8]));
        let data = &bytes[12..12 + len];
        assert_eq!(u32::from_le_bytes(bytes[12 + len..16 + len].try_into().unwrap()), masked_crc(data));
        assert!(data.windows(13).any(|w| w == b"brain.Event:2"));
        let second = &bytes[16 + len..];
        assert!(second.windows(3).any(|w| w == b"a/b"));
        assert!(second.windows(4).any(|w| w == 1.5f32.to_le_bytes()));
    }

    #[test]
    fn metrics_rows_become_stage_tags() {
        let s = scalars_of_metrics_csv("stage,step,metric,value\nactor,600,actor/loss,0.25\nbad row\n");
        assert_eq!(s, vec![("actor/actor/loss".to_string(), 600, 0.25)]);
    }
}
