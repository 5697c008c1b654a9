//! The `qphil` binary end to end: listing, info, rendering, benchmarking, error messages.

use std::process::Command;

fn qphil(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_qphil")).args(args).output().expect("run qphil");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("qphil-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `dir/results.json` of the expert over 20 random pairs of pointmaze-umaze.
fn expert_results(dir: &std::path::Path) -> std::path::PathBuf {
    let results = dir.join("results.json");
    let args = ["eval", "--policy", "expert", "--env", "pointmaze-umaze", "--pairs", "20", "--out"];
    let (ok, _, err) = qphil(&[&args[..], &[results.to_str().unwrap()]].concat());
    assert!(ok, "{err}");
    results
}

#[test]
fn mazes_and_env_info() {
    let (ok, out, _) = qphil(&["mazes", "--json"]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let names: Vec<_> = v.as_array().unwrap().iter().map(|m| m["name"].as_str().unwrap().to_string()).collect();
    assert_eq!(names, ["umaze", "medium", "large", "ultra", "giant", "extreme"]);

    let (ok, out, _) = qphil(&["env", "info", "antmaze-large", "--physics", "gymnasium", "--json"]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["obs_dim"], 29);
    assert_eq!(v["act_dim"], 8);
    assert_eq!(v["free_cells"], 46);
    assert_eq!(v["episode_limit"], 1000);
    assert_eq!(v["physics"], "gymnasium");
    assert_eq!(v["timestep"], 0.01);
    assert_eq!(v["frame_skip"], 5);
    assert_eq!(v["maze_size_m"], serde_json::json!([48.0, 36.0]));

    let (ok, out, _) = qphil(&["env", "info", "pointmaze-medium"]);
    assert!(ok && out.contains("obs_dim") && out.contains("#r.##..#"), "{out}");
}

#[test]
fn custom_maze_files_and_their_errors() {
    let d = temp_dir("custom");
    let good = d.join("mine.txt");
    std::fs::write(&good, "#######\n#r..#g#\n#.#.#.#\n#.....#\n#######\n").unwrap();
    let (ok, out, err) = qphil(&["env", "info", "antmaze-custom", "--maze-file", good.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["env"], "antmaze-custom");
    assert_eq!(v["free_cells"], 12);
    let bad = d.join("bad.txt");
    std::fs::write(&bad, "#######\n#r..#g#\n#.#.?.#\n#######\n").unwrap();
    let (ok, _, err) = qphil(&[
        "render",
        "pointmaze-custom",
        "--maze-file",
        bad.to_str().unwrap(),
        "--out",
        d.join("x.png").to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("unknown character '?' at line 3, column 5"), "{err}");
    assert!(!d.join("x.png").exists());
    let (ok, _, err) = qphil(&["env", "info", "antmaze-medium", "--maze-file", good.to_str().unwrap()]);
    assert!(!ok && err.contains("antmaze-custom"), "{err}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn render_writes_a_png_with_trajectories() {
    let d = temp_dir("render");
    let traj = d.join("t.txt");
    std::fs::write(&traj, "# x y\n0 0\n0,4\n4 4\n\n8 8\n12 8\n").unwrap();
    let png = d.join("maze.png");
    let (ok, out, err) =
        qphil(&["render", "antmaze-medium", "--out", png.to_str().unwrap(), "--trajectory", traj.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("2 trajectories"), "{out}");
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    // 8 x 8 cells of 4 m at 12 px/m.
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let reader = decoder.read_info().unwrap();
    assert_eq!((reader.info().width, reader.info().height), (384, 384));
    std::fs::write(&traj, "0 0\n1 nan\n").unwrap();
    let (ok, _, err) =
        qphil(&["render", "antmaze-medium", "--out", png.to_str().unwrap(), "--trajectory", traj.to_str().unwrap()]);
    assert!(!ok && err.contains("line 2"), "{err}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn render_draws_a_results_file_and_refuses_another_maze() {
    let d = temp_dir("render-results");
    let results = expert_results(&d);
    let png = d.join("results.png");
    let (ok, out, err) =
        qphil(&["render", "pointmaze-umaze", "--results", results.to_str().unwrap(), "--out", png.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("20 episodes (20 successes)"), "{out}");
    // Green end dots: the pixel colour of a success is in the picture.
    let decoder = png::Decoder::new(std::io::Cursor::new(std::fs::read(&png).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let px = info.color_type.samples();
    assert!(buf[..info.buffer_size()].chunks(px).any(|c| c[..3] == [44, 160, 44]), "no success dot drawn");
    let (ok, _, err) =
        qphil(&["render", "pointmaze-medium", "--results", results.to_str().unwrap(), "--out", png.to_str().unwrap()]);
    assert!(!ok && err.contains("holds episodes of pointmaze-umaze, not pointmaze-medium"), "{err}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn bench_sim_reports_a_rate() {
    let (ok, out, err) = qphil(&["bench", "sim", "antmaze-umaze", "--envs", "2", "--steps", "20", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["envs"], 2);
    assert!(v["env_steps_per_s"].as_f64().unwrap() > 0.0);
    assert_eq!(v["physics_errors"], 0);
    let (ok, _, err) = qphil(&["bench", "sim", "pointmaze-umaze", "--envs", "0"]);
    assert!(!ok && err.contains("at least 1"), "{err}");
}

fn png_pixels(path: &std::path::Path) -> (u32, u32, Vec<u8>) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

/// Pixels of exactly colour `c`.
fn count_colour(rgb: &[u8], c: [u8; 3]) -> usize {
    rgb.chunks_exact(3).filter(|p| *p == c).count()
}

#[test]
fn plot_metrics_draws_one_panel_per_curve() {
    let dir = temp_dir("plot-metrics");
    let csv = dir.join("metrics.csv");
    let mut text = String::from("stage,step,metric,value\n");
    for step in 1..=20 {
        text.push_str(&format!("actor,{step},actor/loss,{}\n", 1.0 / step as f64));
        text.push_str(&format!("value,{step},value/loss,{}\n", (step as f64).sqrt()));
    }
    std::fs::write(&csv, text).unwrap();
    let out = dir.join("curves.png");
    let (ok, stdout, err) = qphil(&["plot", "metrics", dir.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(stdout.contains("2 curves"), "{stdout}");
    let (w, h, rgb) = png_pixels(&out);
    assert_eq!((w, h), (840, 280));
    // Each stage's curve and title in its own colour (tab10 blue, then orange), and text ink.
    assert!(count_colour(&rgb, [31, 119, 180]) > 200);
    assert!(count_colour(&rgb, [255, 127, 14]) > 200);
    assert!(count_colour(&rgb, [30, 30, 36]) > 500);

    let (ok, _, err) = qphil(&["plot", "metrics", csv.to_str().unwrap(), "--only", "nothing", "--out", "/dev/null"]);
    assert!(!ok && err.contains("no metric") && err.contains("nothing"), "{err}");
    std::fs::write(&csv, "stage,step,metric,value\nactor,x,actor/loss,1\n").unwrap();
    let (ok, _, err) = qphil(&["plot", "metrics", csv.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!ok && err.contains("line 2"), "{err}");
}

#[test]
fn plot_results_draws_a_row_per_run() {
    let dir = temp_dir("plot-results");
    let results = expert_results(&dir);
    let r = results.to_str().unwrap();
    let out = dir.join("success.png");
    let (ok, stdout, err) = qphil(&["plot", "results", r, r, r, "--labels", "a,b,c", "--out", out.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(stdout.contains("3 runs"), "{stdout}");
    let (_, h, rgb) = png_pixels(&out);
    assert_eq!(h, 70 + 3 * 34 + 50);
    for c in [[31, 119, 180], [255, 127, 14], [44, 160, 44]] {
        assert!(count_colour(&rgb, c) > 50, "{c:?}");
    }
    let (ok, _, err) = qphil(&["plot", "results", r, "--labels", "a,b", "--out", out.to_str().unwrap()]);
    assert!(!ok && err.contains("2 labels for 1 results"), "{err}");
    let (ok, _, err) = qphil(&["plot", "results", dir.join("none.json").to_str().unwrap(), "--out", "/dev/null"]);
    assert!(!ok && err.contains("none.json"), "{err}");
}
