//! `qphil._qphil`: the Rust half of the Python package. It holds no episode logic of its own:
//! [`Sim`] applies one command per env (start a task, step, stay idle) to a batch of envs in
//! this process (`sim_workers::EnvBatch::apply`, the stepping path of `qphil eval`) or in
//! worker processes (`runtime::Lockstep`, the same rows through iceoryx2 shared memory);
//! [`Expert`] and [`Agent`] are the scripted expert and a trained agent on batches of rows.
//! The Gymnasium classes on top of these live in `qphil/envs.py`.
//!
//! Every call that steps or runs a network releases the GIL.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ipc_schemas::{command, EnvCommand, EnvStatus, TaskSpec};
use learner::agents::{AgentOverrides, SlotPolicy, TrainedAgent};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use sim_workers::ant::Physics;
use sim_workers::expert;
use sim_workers::{sample_tasks as draw_tasks, Env, EnvBatch, EnvSpec, Maze, TaskSet};

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// Fails unless `got` is `want`, naming the argument.
fn check_shape(name: &str, got: &[usize], want: &[usize]) -> PyResult<()> {
    if got != want {
        return Err(value_error(format!("{name}: shape {got:?}, expected {want:?}")));
    }
    Ok(())
}

/// The rows of a `[n, d]` f32 array, copied out in row-major order (its shape checked).
fn rows_of(name: &str, a: &PyReadonlyArray2<'_, f32>, n: usize, d: usize) -> PyResult<Vec<f32>> {
    check_shape(name, a.shape(), &[n, d])?;
    Ok(a.as_array().iter().copied().collect())
}

/// `v` as a fresh `[n, d]` NumPy array.
fn array2(py: Python<'_>, n: usize, d: usize, v: Vec<f32>) -> Bound<'_, PyArray2<f32>> {
    Array2::from_shape_vec((n, d), v).expect("n x d values").into_pyarray(py)
}

fn spec_of(env: &str, maze_file: Option<PathBuf>, physics: Option<&str>) -> PyResult<EnvSpec> {
    let physics = physics
        .map(|p| {
            Physics::parse(p).ok_or_else(|| value_error(format!("unknown physics `{p}`: expected d4rl or gymnasium")))
        })
        .transpose()?;
    EnvSpec::parse(env, maze_file.as_deref(), physics).map_err(value_error)
}

/// Moves a value into `Python::detach`'s closure. The closure runs on the calling thread
/// before `detach` returns, so a value that is not `Send` (an iceoryx2 node) never changes
/// threads.
struct OnThisThread<T>(T);
// SAFETY: `detach` runs its closure synchronously on the current thread (see above).
unsafe impl<T> Send for OnThisThread<T> {}

/// Facts of an env id: dimensions, episode rules, the maze and its benchmark tasks.
#[pyfunction]
#[pyo3(signature = (env, maze_file=None, physics=None))]
fn env_spec<'py>(
    py: Python<'py>,
    env: &str,
    maze_file: Option<PathBuf>,
    physics: Option<&str>,
) -> PyResult<Bound<'py, PyDict>> {
    let spec = spec_of(env, maze_file, physics)?;
    let maze: &Maze = &spec.maze;
    let d = PyDict::new(py);
    d.set_item("name", &spec.name)?;
    d.set_item("embodiment", spec.embodiment.prefix())?;
    d.set_item("obs_dim", spec.obs_dim())?;
    d.set_item("act_dim", spec.act_dim())?;
    d.set_item("episode_limit", spec.episode_limit)?;
    d.set_item("success_radius", spec.success_radius)?;
    d.set_item("physics", spec.physics_name())?;
    d.set_item("timestep", spec.timestep())?;
    d.set_item("frame_skip", spec.frame_skip())?;
    d.set_item("maze", maze.name())?;
    d.set_item("rows", maze.rows())?;
    d.set_item("cols", maze.cols())?;
    d.set_item("cell_size", sim_workers::maze::CELL_SIZE)?;
    d.set_item("position_noise", sim_workers::task::POSITION_NOISE)?;
    d.set_item("free_cells", maze.free_cells())?;
    d.set_item("ogbench_tasks", maze.builtin().map(|b| b.ogbench_tasks.to_vec()).unwrap_or_default())?;
    d.set_item("d4rl_cells", maze.d4rl_cells().ok())?;
    Ok(d)
}

/// The built-in maze names, in size order.
#[pyfunction]
fn builtin_mazes() -> Vec<&'static str> {
    sim_workers::maze::BUILTIN_MAZES.iter().map(|b| b.name).collect()
}

/// The tasks `qphil eval` runs for `--tasks d4rl|ogbench --episodes N` or `--pairs N`
/// (`set` = "d4rl", "ogbench" or "random"; `count` is N), as dicts with `task_id`, `seed`
/// (the reset noise's), `init_xy`, `goal_xy` and `group` (the OGBench task, or 0).
#[pyfunction]
#[pyo3(signature = (env, set, count, seed=0, maze_file=None))]
fn sample_tasks<'py>(
    py: Python<'py>,
    env: &str,
    set: &str,
    count: usize,
    seed: u64,
    maze_file: Option<PathBuf>,
) -> PyResult<Vec<Bound<'py, PyDict>>> {
    let spec = spec_of(env, maze_file, None)?;
    let set = match set {
        "d4rl" => TaskSet::D4rl { episodes: count },
        "ogbench" => TaskSet::Ogbench { episodes: count },
        "random" => TaskSet::Random { count },
        other => return Err(value_error(format!("task set `{other}`: expected d4rl, ogbench or random"))),
    };
    let tasks = draw_tasks(&spec.maze, set, seed).map_err(value_error)?;
    tasks
        .iter()
        .map(|t| {
            let d = PyDict::new(py);
            d.set_item("task_id", t.task_id)?;
            d.set_item("seed", t.seed)?;
            d.set_item("init_xy", t.start.to_vec())?;
            d.set_item("goal_xy", t.goal.to_vec())?;
            d.set_item("group", t.group)?;
            Ok(d)
        })
        .collect()
}

/// Checks a dataset file as `qphil train` reads it (keys, shapes, dtypes, episode ends);
/// raises ValueError naming what is wrong.
#[pyfunction]
fn check_dataset(py: Python<'_>, path: PathBuf) -> PyResult<()> {
    py.detach(|| qphil_data::dataset::Dataset::read(&path).map(|_| ())).map_err(value_error)
}

/// Serves as a simulator worker process (the runtime's `qphil sim-worker`) with `args`;
/// returns the exit code. `python -m qphil._worker` calls it.
#[pyfunction]
fn serve_worker(py: Python<'_>, args: Vec<String>) -> i32 {
    py.detach(|| qphil::sim_worker::main_with_args(&args))
}

enum Backend {
    Local(EnvBatch),
    Workers(runtime::Lockstep),
    /// After `close` (the worker processes stopped).
    Closed,
}

/// A batch of envs of one env id, in this process or in worker processes; each call to
/// `apply` gives every env one command.
#[pyclass(module = "qphil._qphil")]
struct Sim {
    spec: Arc<EnvSpec>,
    backend: Mutex<OnThisThread<Backend>>,
    n: usize,
}

#[pymethods]
impl Sim {
    /// `workers = 0`: the envs live in this process. `workers = W`: W processes started
    /// with `worker_command` (a program and its arguments; the env and runtime arguments
    /// are appended) step `num_envs / W` envs each.
    #[new]
    #[pyo3(signature = (env, num_envs, maze_file=None, physics=None, workers=0, worker_command=None, reply_timeout=30.0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        env: &str,
        num_envs: usize,
        maze_file: Option<PathBuf>,
        physics: Option<&str>,
        workers: usize,
        worker_command: Option<Vec<String>>,
        reply_timeout: f64,
    ) -> PyResult<Sim> {
        if num_envs == 0 {
            return Err(value_error("num_envs must be at least 1"));
        }
        let spec = Arc::new(spec_of(env, maze_file.clone(), physics)?);
        let backend = if workers == 0 {
            Backend::Local(EnvBatch::new(spec.clone(), num_envs))
        } else {
            if !num_envs.is_multiple_of(workers) {
                return Err(value_error(format!(
                    "num_envs ({num_envs}) must be a multiple of workers ({workers}): each worker steps the same \
                     number of envs"
                )));
            }
            if !reply_timeout.is_finite() || reply_timeout <= 0.0 {
                return Err(value_error(format!(
                    "reply_timeout must be a positive number of seconds, not {reply_timeout}"
                )));
            }
            let mut program = worker_command.ok_or_else(|| value_error("workers > 0 needs worker_command"))?;
            if program.is_empty() {
                return Err(value_error("worker_command is empty"));
            }
            let mut args = program.split_off(1);
            args.extend(qphil::sim_worker::env_args(env, maze_file.as_deref(), physics.and_then(Physics::parse)));
            let command = runtime::WorkerCommand { program: PathBuf::from(&program[0]), args };
            let config = runtime::LockstepConfig {
                workers,
                envs_per_worker: num_envs / workers,
                obs_dim: spec.obs_dim(),
                act_dim: spec.act_dim(),
                reply_timeout: Duration::from_secs_f64(reply_timeout),
                spin: runtime::rollout::default_spin(workers),
            };
            let started = py.detach(move || OnThisThread(runtime::Lockstep::start(&config, &command)));
            Backend::Workers(started.0.map_err(|e| PyRuntimeError::new_err(e.to_string()))?)
        };
        Ok(Sim { spec, backend: Mutex::new(OnThisThread(backend)), n: num_envs })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.n
    }

    /// The worker processes' ids (empty in process).
    fn worker_pids(&self) -> Vec<u32> {
        match &self.backend.lock().unwrap().0 {
            Backend::Workers(w) => w.pids(),
            _ => Vec::new(),
        }
    }

    /// One command per env. `kinds[i]`: 0 step with `actions[i]`, 1 start the task given by
    /// `task_ids[i]`, `seeds[i]` (its reset noise), `starts[i]`, `goals[i]`, `groups[i]`,
    /// 2 idle. Returns fresh arrays: observations `[N, obs_dim]`, flags, steps and goal
    /// distances `[N]`.
    #[allow(clippy::too_many_arguments, clippy::type_complexity)]
    fn apply<'py>(
        &self,
        py: Python<'py>,
        kinds: PyReadonlyArray1<'py, u32>,
        task_ids: PyReadonlyArray1<'py, u64>,
        seeds: PyReadonlyArray1<'py, u64>,
        starts: PyReadonlyArray2<'py, f64>,
        goals: PyReadonlyArray2<'py, f64>,
        groups: PyReadonlyArray1<'py, u32>,
        actions: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<(
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<u32>>,
        Bound<'py, PyArray1<u32>>,
        Bound<'py, PyArray1<f32>>,
    )> {
        let (n, od, ad) = (self.n, self.spec.obs_dim(), self.spec.act_dim());
        check_shape("kinds", kinds.shape(), &[n])?;
        check_shape("task_ids", task_ids.shape(), &[n])?;
        check_shape("seeds", seeds.shape(), &[n])?;
        check_shape("starts", starts.shape(), &[n, 2])?;
        check_shape("goals", goals.shape(), &[n, 2])?;
        check_shape("groups", groups.shape(), &[n])?;
        let actions = rows_of("actions", &actions, n, ad)?;
        let (kinds, ids, seeds, groups) = (kinds.as_array(), task_ids.as_array(), seeds.as_array(), groups.as_array());
        let (starts, goals) = (starts.as_array(), goals.as_array());
        let mut commands = Vec::with_capacity(n);
        for i in 0..n {
            let kind = kinds[i];
            if kind > command::IDLE {
                return Err(value_error(format!("kinds[{i}] = {kind}: expected 0 (step), 1 (start) or 2 (idle)")));
            }
            let task = TaskSpec {
                task_id: ids[i],
                seed: seeds[i],
                start: [starts[[i, 0]], starts[[i, 1]]],
                goal: [goals[[i, 0]], goals[[i, 1]]],
                group: groups[i],
                _pad: 0,
            };
            if kind == command::START && !task.start.iter().chain(&task.goal).all(|v| v.is_finite()) {
                return Err(value_error(format!(
                    "env {i}: start {:?} and goal {:?} must be finite",
                    task.start, task.goal
                )));
            }
            commands.push(EnvCommand { kind, task, ..Default::default() });
        }
        let mut obs = vec![0.0f32; n * od];
        let mut statuses = vec![EnvStatus::default(); n];
        let backend = &self.backend;
        let result = py.detach(|| {
            let mut guard = backend.lock().unwrap();
            match &mut guard.0 {
                Backend::Local(batch) => {
                    batch.apply(&commands, &actions, &mut obs, &mut statuses).map_err(|e| e.to_string())
                }
                Backend::Workers(w) => w.step(&commands, &actions, &mut statuses, &mut obs).map_err(|e| e.to_string()),
                Backend::Closed => Err("the env is closed".to_string()),
            }
        });
        result.map_err(PyRuntimeError::new_err)?;
        let obs = array2(py, n, od, obs);
        let flags = statuses.iter().map(|s| s.flags).collect::<Vec<_>>().into_pyarray(py);
        let steps = statuses.iter().map(|s| s.steps).collect::<Vec<_>>().into_pyarray(py);
        let dist = statuses.iter().map(|s| s.goal_distance).collect::<Vec<_>>().into_pyarray(py);
        Ok((obs, flags, steps, dist))
    }

    /// The observation of the agent standing still at `goal` (what `info["goal"]` holds).
    fn goal_observation<'py>(&self, py: Python<'py>, goal: [f64; 2]) -> Bound<'py, PyArray1<f32>> {
        Env::goal_observation(&self.spec, goal).into_pyarray(py)
    }

    /// Stops the worker processes now (they also stop when the Sim is collected); a closed
    /// Sim refuses to step.
    fn close(&self) {
        self.backend.lock().unwrap().0 = Backend::Closed;
    }
}

/// The scripted expert (`qphil eval --policy expert`), one per env row.
#[pyclass(module = "qphil._qphil")]
struct Expert {
    experts: Mutex<Vec<expert::Expert>>,
    obs_dim: usize,
    act_dim: usize,
}

#[pymethods]
impl Expert {
    #[new]
    #[pyo3(signature = (env, num_envs, maze_file=None, physics=None))]
    fn new(env: &str, num_envs: usize, maze_file: Option<PathBuf>, physics: Option<&str>) -> PyResult<Expert> {
        let spec = spec_of(env, maze_file, physics)?;
        Ok(Expert {
            experts: Mutex::new((0..num_envs).map(|_| expert::Expert::new(&spec)).collect()),
            obs_dim: spec.obs_dim(),
            act_dim: spec.act_dim(),
        })
    }

    /// Row `index` starts an episode toward `goal` (x, y).
    fn reset(&self, index: usize, goal: [f64; 2]) -> PyResult<()> {
        let mut e = self.experts.lock().unwrap();
        let n = e.len();
        e.get_mut(index).ok_or_else(|| value_error(format!("index {index} out of range for {n} envs")))?.reset(goal);
        Ok(())
    }

    /// Actions `[N, act_dim]` for observations `[N, obs_dim]`.
    fn act<'py>(&self, py: Python<'py>, obs: PyReadonlyArray2<'py, f32>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let n = self.experts.lock().unwrap().len();
        let (od, ad) = (self.obs_dim, self.act_dim);
        let obs = rows_of("obs", &obs, n, od)?;
        let mut actions = vec![0.0f32; n * ad];
        let experts = &self.experts;
        py.detach(|| {
            for (i, e) in experts.lock().unwrap().iter_mut().enumerate() {
                e.act(&obs[i * od..(i + 1) * od], &mut actions[i * ad..(i + 1) * ad]);
            }
        });
        Ok(array2(py, n, ad, actions))
    }
}

/// A trained agent of any kind (`qphil train NAME`), loaded from its run folder, driving
/// `num_envs` rows.
#[pyclass(module = "qphil._qphil")]
struct Agent {
    agent: Arc<dyn TrainedAgent>,
    policy: Mutex<Box<dyn SlotPolicy>>,
    n: usize,
}

#[pymethods]
impl Agent {
    #[new]
    #[pyo3(signature = (checkpoint_dir, num_envs, seed=0))]
    fn new(py: Python<'_>, checkpoint_dir: PathBuf, num_envs: usize, seed: u64) -> PyResult<Agent> {
        let agent =
            py.detach(|| learner::agents::load(&checkpoint_dir, &AgentOverrides::default())).map_err(value_error)?;
        let policy = Mutex::new(agent.clone().policy(num_envs, seed));
        Ok(Agent { agent, policy, n: num_envs })
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.agent.obs_dim()
    }
    #[getter]
    fn act_dim(&self) -> usize {
        self.agent.act_dim()
    }
    /// The policy's name, as `results.json` gives it.
    fn describe(&self) -> String {
        self.agent.describe()
    }

    /// Row `index` starts task `task_id` (a planning agent's sampling seed comes from it and
    /// the load seed, as in `qphil eval`) toward `goal` (x, y).
    fn reset(&self, index: usize, goal: [f64; 2], task_id: u64) -> PyResult<()> {
        if index >= self.n {
            return Err(value_error(format!("index {index} out of range for {} envs", self.n)));
        }
        self.policy.lock().unwrap().start(index, task_id, goal);
        Ok(())
    }

    /// Actions `[N, act_dim]` for observations `[N, obs_dim]` (every row running).
    fn act<'py>(&self, py: Python<'py>, obs: PyReadonlyArray2<'py, f32>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let (n, od, ad) = (self.n, self.agent.obs_dim(), self.agent.act_dim());
        let obs = rows_of("obs", &obs, n, od)?;
        let mut actions = vec![0.0f32; n * ad];
        let running = vec![true; n];
        let policy = &self.policy;
        py.detach(|| policy.lock().unwrap().act_batch(0, &running, &obs, &mut actions));
        Ok(array2(py, n, ad, actions))
    }

    /// Row `index`'s episode ended at `final_xy`: its plan as JSON (QPHIL), or None.
    fn finish(&self, index: usize, final_xy: [f32; 2]) -> PyResult<Option<String>> {
        if index >= self.n {
            return Err(value_error(format!("index {index} out of range for {} envs", self.n)));
        }
        let plan = self.policy.lock().unwrap().finish(index, final_xy);
        plan.map(|p| serde_json_string(&p)).transpose()
    }
}

fn serde_json_string(p: &learner::agents::EpisodePlan) -> PyResult<String> {
    serde_json::to_string(p).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

#[pymodule]
fn _qphil(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Sim>()?;
    m.add_class::<Expert>()?;
    m.add_class::<Agent>()?;
    m.add_function(wrap_pyfunction!(env_spec, m)?)?;
    m.add_function(wrap_pyfunction!(builtin_mazes, m)?)?;
    m.add_function(wrap_pyfunction!(sample_tasks, m)?)?;
    m.add_function(wrap_pyfunction!(check_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(serve_worker, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
