//! The `qphil-sim-worker` binary refuses to start without the runtime's arguments or with a
//! bad env, naming what is wrong (the runtime tests drive it end to end).

use std::process::Command;

fn worker(args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_qphil-sim-worker")).args(args).output().unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn bad_command_lines_are_named() {
    let (code, err) = worker(&["--env", "pointmaze-medium"]);
    assert_eq!(code, Some(2));
    assert!(err.contains("missing --run"), "{err}");
    let runtime =
        ["--run", "abc", "--worker", "0", "--generation", "1", "--envs", "2", "--learner-pid", "0", "--spin-us", "0"];
    let (code, err) = worker(&[&runtime[..], &["--env", "pointmaze-nowhere"]].concat());
    assert_eq!(code, Some(2));
    assert!(err.contains("unknown maze `nowhere`"), "{err}");
    let (code, err) = worker(&[&runtime[..], &["--env", "antmaze-medium", "--physics", "fast"]].concat());
    assert_eq!(code, Some(2));
    assert!(err.contains("unknown physics `fast`"), "{err}");
    let (_, err) = worker(&["--run", "a/b"]);
    assert!(err.contains("bad run id"), "{err}");
}
