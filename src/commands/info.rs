//! `qphil mazes`, `qphil env info`, `qphil dataset info`: facts about mazes, envs and
//! dataset files.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::{Args, Subcommand};
use qphil_data::dataset::Dataset;
use serde_json::json;
use sim_workers::maze::{Maze, BUILTIN_MAZES};
use sim_workers::EnvSpec;

use super::EnvArgs;

#[derive(Args)]
pub struct MazesArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
pub enum EnvCommand {
    /// obs_dim, act_dim, maze size, free cells, episode limit, physics, timestep, frame_skip.
    Info {
        #[command(flatten)]
        env: EnvArgs,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Transitions, episodes, metadata and per-cell coverage.
    Info {
        file: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn mazes_command(args: MazesArgs) -> Result<()> {
    mazes(args.json)
}

pub fn env_command(command: EnvCommand) -> Result<()> {
    match command {
        EnvCommand::Info { env, json } => env_info(&env.spec()?, json),
    }
}

pub fn dataset_command(command: DatasetCommand) -> Result<()> {
    match command {
        DatasetCommand::Info { file, json } => dataset_info(&file, json),
    }
}

fn dataset_info(file: &Path, as_json: bool) -> Result<()> {
    let d = Dataset::read(file)?;
    let episodes = d.episodes();
    let lengths: Vec<usize> = episodes.iter().map(|e| e.len()).collect();
    let maze = d
        .metadata
        .get("maze_grid")
        .and_then(|g| g.as_str())
        .map(|g| Maze::parse("dataset", g))
        .transpose()
        .map_err(|e| anyhow::anyhow!("metadata maze_grid: {e}"))?;
    let coverage = maze.as_ref().map(|m| {
        let mut counts = vec![0usize; m.rows() * m.cols()];
        for (i, j) in d.positions().filter_map(|p| m.cell_of(p)) {
            counts[i * m.cols() + j] += 1;
        }
        counts
    });
    let visited = match (&maze, &coverage) {
        (Some(m), Some(c)) => Some(m.free_cells().iter().filter(|&&(i, j)| c[i * m.cols() + j] > 0).count()),
        _ => None,
    };
    if as_json {
        let v = json!({
            "file": file.display().to_string(),
            "transitions": d.len(),
            "episodes": episodes.len(),
            "episode_length_min": lengths.iter().min(),
            "episode_length_max": lengths.iter().max(),
            "obs_dim": d.obs_dim,
            "act_dim": d.act_dim,
            "has_qpos_qvel": d.qpos.is_some(),
            "free_cells_visited": visited,
            "free_cells": maze.as_ref().map(|m| m.free_cells().len()),
            "coverage_per_cell": coverage.as_ref().zip(maze.as_ref()).map(|(c, m)| m.free_cells().iter().map(|&(i, j)| json!({"cell": [i, j], "transitions": c[i * m.cols() + j]})).collect::<Vec<_>>()),
            "metadata": d.metadata,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("file          {}", file.display());
    println!("transitions   {}", d.len());
    println!(
        "episodes      {} (lengths {}-{})",
        episodes.len(),
        lengths.iter().min().unwrap_or(&0),
        lengths.iter().max().unwrap_or(&0)
    );
    println!(
        "obs_dim       {}  act_dim {}  qpos/qvel {}",
        d.obs_dim,
        d.act_dim,
        if d.qpos.is_some() { "yes" } else { "no" }
    );
    println!("metadata      {}", serde_json::to_string(&without_grid(&d.metadata))?);
    if let (Some(m), Some(c)) = (&maze, &coverage) {
        println!("coverage      {} of {} free cells visited; transitions per cell in 1000s (grid rows as in the maze file, row 0 first):", visited.unwrap_or(0), m.free_cells().len());
        for i in 0..m.rows() {
            let row: Vec<String> = (0..m.cols())
                .map(|j| {
                    if m.is_wall((i, j)) {
                        "    #".to_string()
                    } else {
                        format!("{:5.1}", c[i * m.cols() + j] as f64 / 1000.0)
                    }
                })
                .collect();
            println!("  {}", row.join(""));
        }
    }
    Ok(())
}

fn without_grid(meta: &serde_json::Value) -> serde_json::Value {
    let mut m = meta.clone();
    if let Some(o) = m.as_object_mut() {
        o.remove("maze_grid");
    }
    m
}

fn maze_row(m: &Maze) -> serde_json::Value {
    let b = m.builtin();
    let (longest, _, _) = m.longest_shortest_path();
    json!({
        "name": m.name(),
        "rows": m.rows(),
        "cols": m.cols(),
        "free_cells": m.free_cells().len(),
        "vertex_cells": m.vertex_cells().len(),
        "longest_shortest_path_cells": longest,
        "independent_cycles": m.independent_cycles(),
        "episode_limit": m.episode_limit(),
        "origin": b.map(|b| b.origin).unwrap_or("user map"),
    })
}

fn mazes(as_json: bool) -> Result<()> {
    let rows: Vec<_> = BUILTIN_MAZES.iter().map(|b| maze_row(&Maze::named(b.name).unwrap())).collect();
    if as_json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!("{:<8} {:>7} {:>5} {:>13} {:>6} {:>6}  origin", "maze", "grid", "free", "longest path", "loops", "limit");
    for r in rows {
        println!(
            "{:<8} {:>7} {:>5} {:>13} {:>6} {:>6}  {}",
            r["name"].as_str().unwrap(),
            format!("{}x{}", r["rows"], r["cols"]),
            r["free_cells"].to_string(),
            r["longest_shortest_path_cells"].to_string(),
            r["independent_cycles"].to_string(),
            r["episode_limit"].to_string(),
            r["origin"].as_str().unwrap()
        );
    }
    Ok(())
}

fn env_info(spec: &EnvSpec, as_json: bool) -> Result<()> {
    let m = &spec.maze;
    let ([x0, y0], [x1, y1]) = m.world_bounds();
    let mut info = maze_row(m);
    let extra = json!({
        "env": spec.name,
        "embodiment": spec.embodiment.prefix(),
        "obs_dim": spec.obs_dim(),
        "act_dim": spec.act_dim(),
        "maze": m.name(),
        "maze_size_m": [x1 - x0, y1 - y0],
        "world_bounds": [[x0, y0], [x1, y1]],
        "physics": spec.physics_name(),
        "timestep": spec.timestep(),
        "frame_skip": spec.frame_skip(),
        "control_dt": (spec.timestep() * spec.frame_skip() as f64 * 1e9).round() / 1e9,
        "episode_limit": spec.episode_limit,
        "success_radius": spec.success_radius,
        "solver_iterations": (spec.embodiment == sim_workers::Embodiment::Ant).then_some(spec.ant.solver_iterations),
        "pgs_iterations": (spec.embodiment == sim_workers::Embodiment::Ant).then_some(spec.ant.pgs_iterations),
        "stabilization_iterations": (spec.embodiment == sim_workers::Embodiment::Ant).then_some(spec.ant.stabilization_iterations),
        "max_torque": (spec.embodiment == sim_workers::Embodiment::Ant).then_some(spec.ant.max_torque),
        "grid": m.to_text(),
    });
    info.as_object_mut().unwrap().remove("name");
    info.as_object_mut().unwrap().extend(extra.as_object().unwrap().clone());
    if as_json {
        println!("{}", serde_json::to_string_pretty(&info)?);
        return Ok(());
    }
    let keys = [
        "env",
        "obs_dim",
        "act_dim",
        "maze",
        "rows",
        "cols",
        "maze_size_m",
        "free_cells",
        "vertex_cells",
        "longest_shortest_path_cells",
        "independent_cycles",
        "episode_limit",
        "success_radius",
        "physics",
        "timestep",
        "frame_skip",
        "control_dt",
        "max_torque",
        "solver_iterations",
        "pgs_iterations",
        "stabilization_iterations",
        "origin",
    ];
    for k in keys {
        let v = &info[k];
        if !v.is_null() {
            println!("{k:<28} {}", v.as_str().map(str::to_string).unwrap_or_else(|| v.to_string()));
        }
    }
    print!("{}", m.to_text());
    Ok(())
}
