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

#[test]
fn plot_finetune_draws_a_curve_per_run() {
    let dir = temp_dir("plot-finetune");
    let (a, b) = (dir.join("a"), dir.join("b"));
    for (run, base) in [(&a, 0.6), (&b, 0.7)] {
        std::fs::create_dir_all(run).unwrap();
        let mut text = String::from("stage,step,metric,value\ngoal_policy,1,actor/loss,1\n");
        for k in 0..5u64 {
            let r = base + 0.05 * k as f64;
            for (m, v) in [("eval/success", r), ("eval/ci_low", r - 0.06), ("eval/ci_high", r + 0.06)] {
                text.push_str(&format!("finetune,{},{m},{v}\n", 250_000 * k));
            }
        }
        std::fs::write(run.join("metrics.csv"), text).unwrap();
    }
    let out = dir.join("ft.png");
    let (ok, stdout, err) =
        qphil(&["plot", "finetune", a.to_str().unwrap(), b.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(stdout.contains("2 runs"), "{stdout}");
    let (_, h, rgb) = png_pixels(&out);
    assert_eq!(h, 360);
    for c in [[31, 119, 180], [255, 127, 14], [30, 30, 36]] {
        assert!(count_colour(&rgb, c) > 100, "{c:?}");
    }
    // A folder without fine-tuning evaluations (an offline run's metrics) is refused by name.
    std::fs::write(b.join("metrics.csv"), "stage,step,metric,value\ngoal_policy,1,actor/loss,1\n").unwrap();
    let (ok, _, err) = qphil(&["plot", "finetune", b.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!ok && err.contains("no fine-tuning evaluations") && err.contains("b/metrics.csv"), "{err}");
    let (ok, _, err) = qphil(&["plot", "finetune", a.to_str().unwrap(), "--labels", "x,y", "--out", "/dev/null"]);
    assert!(!ok && err.contains("2 labels for 1 folders"), "{err}");
}

/// Starts `qphil args`, waits until `midway()` holds (at most 60 s), checks it is still
/// running and SIGKILLs it.
fn kill_midway(args: &[&str], midway: impl Fn() -> bool) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_qphil"))
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !midway() && t0.elapsed() < std::time::Duration::from_secs(60) {
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    assert!(child.try_wait().unwrap().is_none(), "qphil {args:?} ended before the kill: make it longer");
    child.kill().unwrap();
    child.wait().unwrap();
}

/// Every file of a folder (not its temporary names): name -> bytes.
fn folder_files(dir: &std::path::Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .filter(|e| e.path().is_file() && !e.file_name().to_string_lossy().starts_with('.'))
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect()
}

#[test]
fn a_killed_collect_leaves_no_file_and_a_rerun_equals_an_uninterrupted_one() {
    let dir = temp_dir("kill-collect");
    let (killed, whole) = (dir.join("killed.npz"), dir.join("whole.npz"));
    let args = |out: &std::path::Path| {
        ["collect", "antmaze-umaze", "--style", "diverse", "--episodes", "40", "--seed", "2", "--out"]
            .iter()
            .map(|s| s.to_string())
            .chain([out.to_str().unwrap().to_string()])
            .collect::<Vec<_>>()
    };
    let a = args(&killed);
    // Midway: the collection has run for a while (it writes nothing before its end).
    let t0 = std::time::Instant::now();
    kill_midway(&a.iter().map(String::as_str).collect::<Vec<_>>(), || t0.elapsed().as_millis() > 500);
    assert!(!killed.exists(), "a killed collection left a file under its final name");
    let (ok, _, err) = qphil(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{err}");
    let (ok, _, err) = qphil(&args(&whole).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{err}");
    assert!(std::fs::read(&killed).unwrap() == std::fs::read(&whole).unwrap(), "rerun != uninterrupted");
}

#[test]
fn a_killed_training_resumes_to_the_files_of_an_uninterrupted_one() {
    let dir = temp_dir("kill-train");
    let data = dir.join("pm.npz");
    let (ok, _, err) = qphil(&[
        "collect",
        "pointmaze-medium",
        "--style",
        "diverse",
        "--episodes",
        "60",
        "--seed",
        "0",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let cfg = dir.join("gcbc.toml");
    std::fs::write(&cfg, "steps = 20000\nhidden = [64, 64]\n").unwrap();
    // `--save-every` snapshots show how far the stage got: the kill lands after the first.
    let train = |out: &std::path::Path, extra: &[&str]| {
        let base = [
            "train",
            "gcbc",
            "--dataset",
            data.to_str().unwrap(),
            "--config",
            cfg.to_str().unwrap(),
            "--save-every",
            "500",
        ];
        [&base[..], &["--out", out.to_str().unwrap()], extra].concat().iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let (killed, whole) = (dir.join("killed"), dir.join("whole"));
    let a = train(&killed, &[]);
    kill_midway(&a.iter().map(String::as_str).collect::<Vec<_>>(), || {
        killed.join("steps-500/actor.safetensors").exists()
    });
    assert!(!killed.join("actor.safetensors").exists(), "a killed stage left a checkpoint");
    let (ok, out, err) = qphil(&train(&killed, &["--resume"]).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{out}{err}");
    let (ok, out, err) = qphil(&train(&whole, &[]).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{out}{err}");
    let (k, w) = (folder_files(&killed), folder_files(&whole));
    assert_eq!(k.keys().collect::<Vec<_>>(), w.keys().collect::<Vec<_>>());
    for (name, bytes) in &w {
        // The event file stamps its write time; its scalars are metrics.csv's.
        if !name.contains("tfevents") {
            assert!(&k[name] == bytes, "{name} differs after the resume");
        }
    }
}

/// A 256 KiB tmpfs mounted at `dir` (the tests run as root); None, said on stderr, where
/// this machine refuses the mount.
fn small_tmpfs(dir: &std::path::Path) -> Option<()> {
    std::fs::create_dir_all(dir).unwrap();
    let out = Command::new("mount").args(["-t", "tmpfs", "-o", "size=256k", "tmpfs", dir.to_str().unwrap()]).output();
    match out {
        Ok(o) if o.status.success() => Some(()),
        other => {
            eprintln!("SKIPPED: cannot mount a tmpfs here ({other:?})");
            None
        }
    }
}

/// Fills the tmpfs at `dir` with a file `filler`.
fn fill(dir: &std::path::Path) {
    let filler = vec![7u8; 4096];
    let mut f = std::fs::File::create(dir.join("filler")).unwrap();
    while std::io::Write::write_all(&mut f, &filler).is_ok() {}
}

/// Removes [`fill`]'s file and remounts the tmpfs at `dir` read-only.
fn remount_read_only(dir: &std::path::Path) {
    std::fs::remove_file(dir.join("filler")).unwrap();
    let ro = Command::new("mount").args(["-o", "remount,ro", dir.to_str().unwrap()]).status().unwrap();
    assert!(ro.success());
}

#[test]
fn a_full_or_read_only_disk_is_named_and_the_previous_files_stay_whole() {
    let dir = temp_dir("full-disk").join("mnt");
    if small_tmpfs(&dir).is_none() {
        return;
    }
    let umount = || Command::new("umount").arg(&dir).status();
    let results = expert_results(&dir);
    let before = std::fs::read(&results).unwrap();
    let out = results.to_str().unwrap();
    // Fill the disk, then ask for a file far larger than what is left.
    fill(&dir);
    let args = ["eval", "--policy", "expert", "--env", "pointmaze-umaze", "--pairs", "2000", "--out", out];
    let (ok, _, err) = qphil(&args);
    assert!(!ok && err.contains("No space left on device") && err.contains("results.json"), "{err}");
    assert!(std::fs::read(&results).unwrap() == before, "the earlier results.json changed");
    let names: Vec<String> =
        std::fs::read_dir(&dir).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(names.len(), 2, "a temporary file was left: {names:?}");
    // Read-only: the same.
    remount_read_only(&dir);
    let (ok, _, err) = qphil(&args);
    assert!(!ok && err.contains("Read-only file system"), "{err}");
    assert!(std::fs::read(&results).unwrap() == before);
    assert!(umount().unwrap().success());
}

/// `qphil train` on a full disk: the error names the file and the disk, and the run folder's
/// earlier checkpoint, settings and metrics stay byte for byte as they were.
#[test]
fn a_full_disk_during_training_keeps_the_previous_checkpoint() {
    let tmp = temp_dir("full-disk-train");
    let dir = tmp.join("mnt");
    if small_tmpfs(&dir).is_none() {
        return;
    }
    let data = tmp.join("d.npz");
    let config = tmp.join("gcbc.toml");
    std::fs::write(&config, "hidden = [64, 64]\nbatch = 16\nsteps = 20\n").unwrap();
    let collect = ["collect", "pointmaze-umaze", "--style", "diverse", "--episodes", "4", "--steps", "50"];
    let (ok, _, err) = qphil(&[&collect[..], &["--out", data.to_str().unwrap()]].concat());
    assert!(ok, "{err}");
    let run = dir.join("run");
    let train = ["train", "gcbc", "--dataset", data.to_str().unwrap(), "--config", config.to_str().unwrap()];
    let (ok, _, err) = qphil(&[&train[..], &["--out", run.to_str().unwrap()]].concat());
    assert!(ok, "{err}");
    let files = |d: &std::path::Path| -> std::collections::BTreeMap<String, Vec<u8>> {
        std::fs::read_dir(d)
            .unwrap()
            .flatten()
            .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
            .collect()
    };
    let before = files(&run);
    assert!(before.contains_key("actor.safetensors"), "{:?}", before.keys());
    fill(&dir);
    let again = [&train[..], &["--out", run.to_str().unwrap(), "--stage", "actor", "--seed", "1"]].concat();
    let (ok, _, err) = qphil(&again);
    assert!(!ok && err.contains("No space left on device"), "{err}");
    assert!(err.contains(run.to_str().unwrap()), "the error names the file: {err}");
    let after = files(&run);
    assert_eq!(after.keys().collect::<Vec<_>>(), before.keys().collect::<Vec<_>>(), "files came or went");
    for (name, bytes) in &before {
        assert!(&after[name] == bytes, "{name} changed");
    }
    // A read-only folder: the same.
    remount_read_only(&dir);
    let (ok, _, err) = qphil(&again);
    assert!(!ok && err.contains("Read-only file system") && err.contains(run.to_str().unwrap()), "{err}");
    assert!(files(&run) == before, "a file changed");
    assert!(Command::new("umount").arg(&dir).status().unwrap().success());
}

/// `--resume` refuses a results file whose episodes are not this run's tasks (found while
/// writing the `results` fuzz target): a task the run does not have, a task recorded twice,
/// a task with another start. The file itself is left as it was.
#[test]
fn resume_refuses_episodes_that_are_not_the_runs_tasks() {
    let dir = temp_dir("resume-foreign");
    let results = expert_results(&dir);
    let good: serde_json::Value = serde_json::from_slice(&std::fs::read(&results).unwrap()).unwrap();
    type Edit = fn(&mut Vec<serde_json::Value>);
    let cases: [(&str, Edit); 3] = [
        ("task 99, which this run does not have", |e| e[0]["task_id"] = 99.into()),
        ("records task 1 twice", |e| e[0] = e[1].clone()),
        ("task 2 of the results file goes from", |e| e[2]["start"][0] = 0.5.into()),
    ];
    for (wanted, edit) in cases {
        let mut v = good.clone();
        v["complete"] = false.into();
        edit(v["episodes"].as_array_mut().unwrap());
        let text = serde_json::to_vec(&v).unwrap();
        std::fs::write(&results, &text).unwrap();
        let args = ["eval", "--policy", "expert", "--env", "pointmaze-umaze", "--pairs", "20", "--resume", "--out"];
        let (ok, _, err) = qphil(&[&args[..], &[results.to_str().unwrap()]].concat());
        assert!(!ok && err.contains(wanted), "wanted `{wanted}`: {err}");
        assert!(std::fs::read(&results).unwrap() == text, "the refused file changed");
    }
    // An agent's run-time settings given to the expert are refused, not ignored.
    let args = ["eval", "--policy", "expert", "--env", "pointmaze-umaze", "--pairs", "20", "--approach-step", "3"];
    let (ok, _, err) = qphil(&[&args[..], &["--out", dir.join("never.json").to_str().unwrap()]].concat());
    assert!(!ok && err.contains("the scripted expert has none of them"), "{err}");
}

/// `--resume` with more `--pairs` than a finished file's extends it: the file's episodes are
/// kept, only the new pairs run, and the result is the larger run's, episode for episode.
/// Fewer pairs than the file's, or OGBench's tasks, are refused and leave the file as it was.
#[test]
fn resume_with_more_pairs_extends_a_finished_run() {
    let dir = temp_dir("resume-extend");
    let run = |pairs: &str, out: &std::path::Path, resume: bool| {
        let args = ["eval", "--policy", "expert", "--env", "pointmaze-umaze", "--jobs", "1", "--pairs", pairs];
        let tail = [&["--out", out.to_str().unwrap()][..], if resume { &["--resume"] } else { &[] }].concat();
        qphil(&[&args[..], &tail[..]].concat())
    };
    let episodes = |p: &std::path::Path| {
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
        (v["tasks"].clone(), v["episodes"].as_array().unwrap().clone())
    };
    let (small, extended, full) = (dir.join("small.json"), dir.join("extended.json"), dir.join("full.json"));
    assert!(run("8", &small, false).0);
    std::fs::copy(&small, &extended).unwrap();
    let (ok, _, err) = run("20", &extended, true);
    assert!(ok, "{err}");
    assert!(err.contains("tasks 12/12"), "only the 12 new pairs run: {err}");
    assert!(run("20", &full, false).0);
    let (tasks, got) = episodes(&extended);
    assert_eq!(tasks, "random pairs x 20");
    assert_eq!(got, episodes(&full).1, "the extended run differs from a 20-pair one");
    assert_eq!(got[..8], episodes(&small).1[..], "the file's 8 episodes were not kept");
    let before = std::fs::read(&extended).unwrap();
    let (ok, _, err) = run("5", &extended, true);
    assert!(!ok && err.contains("cannot resume") && err.contains("random pairs x 20"), "{err}");
    let args = ["eval", "--policy", "expert", "--env", "pointmaze-medium", "--tasks", "ogbench", "--episodes"];
    let ogbench = |n: &str, resume: bool| {
        let tail = [&["--out", full.to_str().unwrap()][..], if resume { &["--resume"] } else { &[] }].concat();
        qphil(&[&args[..], &[n], &tail[..]].concat())
    };
    assert!(std::fs::read(&extended).unwrap() == before, "the refused file changed");
    assert!(ogbench("1", false).0);
    let before = std::fs::read(&full).unwrap();
    let (ok, _, err) = ogbench("2", true);
    assert!(!ok && err.contains("cannot resume"), "{err}");
    assert!(std::fs::read(&full).unwrap() == before, "the refused OGBench file changed");
}

/// Every settings file RESULTS.md points to in `benches/` (`qphil-*.toml`, QPHIL's, and
/// `finetune-*.toml`, `qphil finetune`'s) loads:
/// a misspelt key or a wrong type in a published recipe fails here, not in a user's run.
#[test]
fn the_committed_qphil_configs_load() {
    let benches = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("benches");
    let mut configs: Vec<_> = std::fs::read_dir(&benches)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .filter(|p| p.file_name().unwrap().to_str().unwrap().starts_with("qphil-"))
        .collect();
    configs.sort();
    assert!(configs.len() >= 4, "{configs:?}");
    for c in &configs {
        let (ok, out, err) = qphil(&["train", "qphil", "--config", c.to_str().unwrap(), "--print-config"]);
        assert!(ok, "{}: {err}", c.display());
        assert!(out.contains("[landmark_policy]"), "{}: {out}", c.display());
    }
    // The fine-tuning recipes (`finetune-*.toml`) load as `qphil finetune` settings.
    let finetune: Vec<_> = std::fs::read_dir(&benches)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_str().unwrap().starts_with("finetune-"))
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    assert!(!finetune.is_empty());
    for c in &finetune {
        let (ok, out, err) = qphil(&["finetune", "--config", c.to_str().unwrap(), "--print-config"]);
        assert!(ok, "{}: {err}", c.display());
        assert!(out.contains("planner_every"), "{}: {out}", c.display());
    }
    // And a bad one is refused, naming the key.
    let dir = temp_dir("configs");
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[planner]\ncontext_length = 64\n").unwrap();
    let (ok, _, err) = qphil(&["train", "qphil", "--config", bad.to_str().unwrap(), "--print-config"]);
    assert!(!ok && err.contains("context_length"), "{err}");
}
