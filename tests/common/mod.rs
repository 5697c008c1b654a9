//! Helpers shared by the end-to-end tests that watch and signal processes.
#![allow(dead_code)]

pub mod run;

/// Pids whose parent is `pid` (from /proc), not counting zombies.
pub fn children(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(p) = entry.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{p}/stat")) else { continue };
        let rest: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..].split(' ').collect();
        if rest[0] != "Z" && rest[1].parse::<u32>().ok() == Some(pid) {
            out.push(p);
        }
    }
    out
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

/// Sends `sig` to `pid` (a process the test started, or one of its children).
pub fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) with a pid and a signal number; no memory is shared.
    unsafe { libc_kill(pid as i32, sig) };
}
