//! Datasets: collection styles, the .npz writer and reader, NumPy interoperability, refusal
//! of broken files, the expert on fixed tasks, and byte-identical output whatever --jobs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use qphil_data::dataset::Dataset;
use qphil_data::npz::{write_npz, NpyArray};
use sim_workers::collect::{collect, CollectConfig, Style};
use sim_workers::{sample_tasks, EnvSpec, TaskSet};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qphil-ds-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn small(env: &str, style: Style, episodes: usize, steps: usize, seed: u64) -> Dataset {
    let spec = EnvSpec::parse(env, None, None).unwrap();
    collect(&spec, &CollectConfig { style, episodes, steps, noise: 0.2, seed, corner_visits: 0.0 }, 2, &|_, _| {})
        .unwrap()
}

#[test]
fn every_style_round_trips_through_the_writer_and_reader() {
    for style in [Style::Diverse, Style::Play, Style::Navigate, Style::Stitch] {
        let d = small("pointmaze-medium", style, 6, 120, 1);
        assert_eq!(d.len(), 720);
        assert_eq!(d.episodes().len(), 6);
        assert!(d.episodes().iter().all(|e| e.len() == 120));
        let back = Dataset::from_npz_bytes(&d.to_npz_bytes(), "mem").unwrap();
        assert_eq!(back, d, "{style:?}");
        assert_eq!(back.metadata["style"], style.name());
        assert_eq!(back.metadata["env"], "pointmaze-medium");
        assert!(d.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
    }
    // The ant's dataset carries qpos and qvel, equal to the observation's two parts.
    let d = small("antmaze-umaze", Style::Navigate, 2, 40, 3);
    let (qp, qv) = (d.qpos.as_ref().unwrap(), d.qvel.as_ref().unwrap());
    assert_eq!((qp.len(), qv.len()), (80 * 15, 80 * 14));
    assert_eq!(&qp[15..30], &d.observation(1)[..15]);
    assert_eq!(&qv[14..28], &d.observation(1)[15..]);
    assert_eq!(Dataset::from_npz_bytes(&d.to_npz_bytes(), "mem").unwrap(), d);
}

#[test]
fn styles_pick_their_goals() {
    let spec = EnvSpec::parse("pointmaze-large", None, None).unwrap();
    let maze = spec.maze.clone();
    let goal_cells = |d: &Dataset| -> std::collections::HashSet<(usize, usize)> {
        d.goals.chunks_exact(2).map(|g| maze.cell_of([g[0] as f64, g[1] as f64]).unwrap()).collect()
    };
    let play = small("pointmaze-large", Style::Play, 20, 50, 2);
    assert!(goal_cells(&play).iter().all(|c| maze.goal_cells().contains(c)));
    let nav = small("pointmaze-large", Style::Navigate, 4, 1001, 2);
    let vertex = maze.vertex_cells();
    assert!(goal_cells(&nav).iter().all(|c| vertex.contains(c)));
    // New goals on arrival: several goals within one long episode.
    let first: std::collections::HashSet<_> =
        nav.goals[..2002].chunks_exact(2).map(|g| (g[0].to_bits(), g[1].to_bits())).collect();
    assert!(first.len() >= 3, "navigate changed goal {} times in 1001 steps", first.len() - 1);
    let stitch = small("pointmaze-large", Style::Stitch, 20, 201, 2);
    for e in stitch.episodes() {
        let s = stitch.observation(e.start);
        let g = &stitch.goals[2 * e.start..2 * e.start + 2];
        let (sc, gc) =
            (maze.cell_of([s[0] as f64, s[1] as f64]).unwrap(), maze.cell_of([g[0] as f64, g[1] as f64]).unwrap());
        assert_eq!(maze.distance(sc, gc), Some(4), "stitch goal 4 BFS steps away");
    }
    // Diverse goals stay put within an episode, and differ between episodes.
    let div = small("pointmaze-large", Style::Diverse, 10, 100, 2);
    for e in div.episodes() {
        assert!(div.goals[2 * e.start..2 * e.end]
            .chunks_exact(2)
            .all(|g| g == &div.goals[2 * e.start..2 * e.start + 2]));
    }
    assert!(goal_cells(&div).len() > 3);
    assert!(sim_workers::collect::check_style(Style::Play, &sim_workers::maze::Maze::named("giant").unwrap()).is_err());
}

#[test]
fn reads_numpy_written_files() {
    for f in ["numpy_small.npz", "numpy_small_compressed.npz"] {
        let d = Dataset::read(&fixture(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!((d.len(), d.obs_dim, d.act_dim), (3, 4, 2));
        assert_eq!(d.observations, (0..12).map(|k| k as f32 * 0.5).collect::<Vec<_>>());
        assert_eq!(d.actions, vec![0.1, -0.2, 0.3, 0.4, -1.0, 1.0]);
        assert_eq!(d.terminals, vec![0.0, 0.0, 1.0]);
        assert_eq!(d.metadata["env"], "pointmaze-umaze");
        assert!(d.metadata["written_by"].as_str().unwrap().starts_with("numpy"));
    }
}

/// The other way: NumPy reads what qphil writes. Needs a Python with NumPy: `QPHIL_PYTHON`,
/// else `python3`; .ci/run provides one. Without one the test says so and checks nothing more.
#[test]
fn numpy_reads_qphil_files() {
    let python = std::env::var("QPHIL_PYTHON").unwrap_or_else(|_| "python3".into());
    let has_numpy =
        Command::new(&python).args(["-c", "import numpy"]).output().map(|o| o.status.success()).unwrap_or(false);
    if !has_numpy {
        eprintln!("numpy_reads_qphil_files: no NumPy in `{python}`, skipped (set QPHIL_PYTHON)");
        return;
    }
    let d = small("antmaze-umaze", Style::Diverse, 2, 30, 5);
    let dir = temp("numpy");
    let f = dir.join("q.npz");
    std::fs::write(&f, d.to_npz_bytes()).unwrap();
    let script = r#"
import json, sys, numpy as np
d = np.load(sys.argv[1])
out = {k: [str(d[k].dtype), list(d[k].shape)] for k in d.files}
out["obs_sum"] = float(d["observations"].astype(np.float64).sum())
out["meta_style"] = json.loads(d["metadata"].item())["style"]
out["last_terminal"] = float(d["terminals"][-1])
print(json.dumps(out))
"#;
    let o = Command::new(&python).arg("-c").arg(script).arg(&f).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["observations"], serde_json::json!(["float32", [60, 29]]));
    assert_eq!(v["actions"], serde_json::json!(["float32", [60, 8]]));
    assert_eq!(v["terminals"], serde_json::json!(["float32", [60]]));
    assert_eq!(v["qpos"], serde_json::json!(["float32", [60, 15]]));
    assert_eq!(v["qvel"], serde_json::json!(["float32", [60, 14]]));
    assert_eq!(v["goals"], serde_json::json!(["float32", [60, 2]]));
    assert_eq!(v["meta_style"], "diverse");
    assert_eq!(v["last_terminal"], 1.0);
    let ours: f64 = d.observations.iter().map(|&x| x as f64).sum();
    assert!((v["obs_sum"].as_f64().unwrap() - ours).abs() < 1e-6 * ours.abs().max(1.0));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn broken_files_are_refused_with_the_key_and_the_problem() {
    let good = std::fs::read(fixture("numpy_small.npz")).unwrap();
    let msg = |bytes: &[u8]| Dataset::from_npz_bytes(bytes, "f.npz").unwrap_err().to_string();
    let e = msg(&good[..good.len() / 2]);
    assert!(e.contains("f.npz") && (e.contains("truncated") || e.contains("cut short")), "{e}");
    let e = msg(&good[..good.len() - 10]);
    assert!(e.contains("truncated") || e.contains("cut short"), "{e}");
    // One flipped byte inside an array's data: the checksum catches it.
    let mut bad = good.clone();
    let at = good.windows(4).position(|w| w == b"\x93NUM").unwrap() + 130;
    bad[at] ^= 0x40;
    let e = msg(&bad);
    assert!(e.contains("checksum"), "{e}");
    assert!(msg(b"hello, this is not a zip file at all").contains("not a .npz"));

    let write = |arrays: &[(&str, &NpyArray)]| {
        let mut v = Vec::new();
        write_npz(&mut v, arrays).unwrap();
        v
    };
    let obs = NpyArray::f32(vec![3, 4], vec![0.0; 12]);
    let act = NpyArray::f32(vec![3, 2], vec![0.0; 6]);
    let term = NpyArray::f32(vec![3], vec![0.0, 0.0, 1.0]);
    let goals = NpyArray::f32(vec![3, 2], vec![0.0; 6]);
    assert!(Dataset::from_npz_bytes(
        &write(&[("observations", &obs), ("actions", &act), ("terminals", &term), ("goals", &goals)]),
        "ok"
    )
    .is_ok());
    let goals3 = NpyArray::f32(vec![3, 3], vec![0.0; 9]);
    let e = msg(&write(&[("observations", &obs), ("actions", &act), ("terminals", &term), ("goals", &goals3)]));
    assert!(e.contains("key `goals`") && e.contains("expected 2 columns"), "{e}");
    let mut nan = vec![0.0; 12];
    nan[9] = f32::NAN;
    let e = msg(&write(&[
        ("observations", &NpyArray::f32(vec![3, 4], nan)),
        ("actions", &act),
        ("terminals", &term),
        ("goals", &goals),
    ]));
    assert!(e.contains("key `observations`") && e.contains("NaN at row 2, column 1"), "{e}");
    let act2 = NpyArray::f32(vec![2, 2], vec![0.0; 4]);
    let e = msg(&write(&[("observations", &obs), ("actions", &act2), ("terminals", &term), ("goals", &goals)]));
    assert!(e.contains("key `actions`") && e.contains("2 rows"), "{e}");
    let open = NpyArray::f32(vec![3], vec![0.0, 1.0, 0.0]);
    let e = msg(&write(&[("observations", &obs), ("actions", &act), ("terminals", &open), ("goals", &goals)]));
    assert!(e.contains("key `terminals`") && e.contains("not terminal"), "{e}");
    let e = msg(&write(&[("observations", &obs), ("terminals", &term), ("goals", &goals)]));
    assert!(e.contains("key `actions`: missing"), "{e}");
    let f64obs = NpyArray { shape: vec![3, 4], data: qphil_data::npz::NpyData::F64(vec![0.0; 12]) };
    let e = msg(&write(&[("observations", &f64obs), ("actions", &act), ("terminals", &term), ("goals", &goals)]));
    assert!(e.contains("expected float32 (<f4), found <f8"), "{e}");
}

#[test]
fn the_expert_reaches_the_goal_on_a_fixed_medium_task() {
    for env in ["antmaze-medium", "pointmaze-medium"] {
        let spec = Arc::new(EnvSpec::parse(env, None, None).unwrap());
        // OGBench medium task 1: (1,1) -> (6,6), the long diagonal, 3 noisy episodes.
        let tasks: Vec<_> = sample_tasks(&spec.maze, TaskSet::Ogbench { episodes: 3 }, 0)
            .unwrap()
            .into_iter()
            .filter(|t| t.group == 1)
            .collect();
        let execution = qphil::eval::Execution::InProcess { jobs: 1, envs: 3 };
        let results =
            qphil::eval::evaluate(spec.clone(), &tasks, &execution, qphil::eval::ExpertPolicy::new, false, &|_| {})
                .unwrap()
                .results;
        assert_eq!(results.len(), 3);
        for r in &results {
            assert!(r.success && r.final_distance <= 0.5 && r.steps < 1000, "{env}: {r:?}");
        }
    }
}

#[test]
fn collect_gives_identical_bytes_whatever_jobs() {
    let dir = temp("jobs");
    let q = env!("CARGO_BIN_EXE_qphil");
    for env in ["antmaze-umaze", "pointmaze-medium"] {
        let mut files = Vec::new();
        for jobs in ["1", "2"] {
            let f = dir.join(format!("{env}-{jobs}.npz"));
            let o = Command::new(q)
                .args([
                    "collect",
                    env,
                    "--style",
                    "diverse",
                    "--episodes",
                    "3",
                    "--steps",
                    "40",
                    "--seed",
                    "7",
                    "--jobs",
                    jobs,
                    "--out",
                ])
                .arg(&f)
                .output()
                .unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            files.push(std::fs::read(&f).unwrap());
        }
        assert_eq!(files[0], files[1], "{env}: --jobs 1 and --jobs 2 differ");
        let d = Dataset::from_npz_bytes(&files[0], "x").unwrap();
        assert_eq!(d.len(), 120);
    }
    // No temporary file left behind, and dataset info reads the result.
    let left: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    let o =
        Command::new(q).args(["dataset", "info", "--json"]).arg(dir.join("pointmaze-medium-1.npz")).output().unwrap();
    assert!(o.status.success());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((v["transitions"].as_u64(), v["episodes"].as_u64()), (Some(120), Some(3)));
    assert_eq!(v["metadata"]["seed"], 7);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn corner_visits_put_the_expert_on_wall_corners_and_leave_the_rest_unchanged() {
    let spec = EnvSpec::parse("antmaze-medium", None, None).unwrap();
    let run = |corner_visits: f64| {
        let cfg = CollectConfig { style: Style::Diverse, episodes: 4, steps: 1001, noise: 0.2, seed: 5, corner_visits };
        collect(&spec, &cfg, 2, &|_, _| {}).unwrap()
    };
    let near = |d: &Dataset, within: f64| {
        let n = (0..d.len()).filter(|&t| {
            let o = d.observation(t);
            spec.maze.wall_clearance([o[0] as f64, o[1] as f64]) < within
        });
        n.count() as f64 / d.len() as f64
    };
    let (plain, visiting) = (run(0.0), run(5.0));
    assert!(near(&plain, 0.4) < 0.005, "the expert alone keeps off the walls: {}", near(&plain, 0.4));
    assert!(near(&visiting, 0.4) > 0.01, "with visits the torso meets wall corners: {}", near(&visiting, 0.4));
    assert_eq!(visiting.metadata["corner_visits"], 5.0);
    assert!(plain.metadata.get("corner_visits").is_none(), "0 visits: the metadata of before");
    // The visits draw from their own stream: the episodes start where they did.
    assert_eq!(plain.observation(0), visiting.observation(0));
    let bad =
        CollectConfig { style: Style::Diverse, episodes: 1, steps: 10, noise: 0.2, seed: 5, corner_visits: f64::NAN };
    assert!(collect(&spec, &bad, 1, &|_, _| {}).unwrap_err().contains("corner visits"));
}
