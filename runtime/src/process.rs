//! Worker processes: spawning (own process group, death signal tied to the learner), a Linux
//! pidfd per worker that becomes readable the moment it dies, termination and reaping; and the
//! SIGINT/SIGTERM flag every qphil process checks between steps.

use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::RuntimeError;

/// How to start one worker process: the program and its arguments; the runtime appends
/// `--run ID --worker W --generation G --envs M --learner-pid PID`.
#[derive(Clone, Debug)]
pub struct WorkerCommand {
    pub program: PathBuf,
    pub args: Vec<String>,
}

/// A running worker process.
pub struct WorkerProcess {
    child: Child,
    pidfd: i32,
}

impl WorkerProcess {
    /// Spawns the worker in its own process group (a terminal's Ctrl-C reaches the learner
    /// only, which then stops the workers itself) with [`LEARNER_DEATH_SIGNAL`] as its
    /// parent-death signal.
    /// Spawn from a thread that outlives the worker: Linux sends the death signal when the
    /// spawning thread ends.
    pub fn spawn(command: &WorkerCommand, extra: &[String]) -> Result<WorkerProcess, RuntimeError> {
        let mut cmd = Command::new(&command.program);
        cmd.args(&command.args).args(extra);
        // SAFETY: only async-signal-safe calls between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                libc::setpgid(0, 0);
                libc::prctl(libc::PR_SET_PDEATHSIG, LEARNER_DEATH_SIGNAL);
                Ok(())
            });
        }
        let child = cmd
            .spawn()
            .map_err(|e| RuntimeError::Worker(format!("cannot start worker `{}`: {e}", command.program.display())))?;
        // SAFETY: plain syscall; the pid is our unreaped child, so it cannot be recycled.
        let pidfd = unsafe { libc::syscall(libc::SYS_pidfd_open, child.id() as libc::pid_t, 0) } as i32;
        if pidfd < 0 {
            let err = std::io::Error::last_os_error();
            let mut child = child;
            let _ = child.kill();
            let _ = child.wait();
            return Err(RuntimeError::Worker(format!("pidfd_open failed ({err}); qphil needs Linux 5.3 or newer")));
        }
        Ok(WorkerProcess { child, pidfd })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Readable once the process has died.
    pub fn pidfd(&self) -> i32 {
        self.pidfd
    }

    /// The exit status if the process has ended (reaps it).
    pub fn try_exit(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// Kills the process (SIGKILL) and reaps it.
    pub fn kill(&mut self) -> Option<ExitStatus> {
        let _ = self.child.kill();
        self.child.wait().ok()
    }

    /// SIGTERM, then SIGKILL if it has not exited within `grace`; reaps it.
    pub fn terminate(&mut self, grace: Duration) -> Option<ExitStatus> {
        if let Some(s) = self.try_exit() {
            return Some(s);
        }
        // SAFETY: signalling our own unreaped child.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let t0 = Instant::now();
        while t0.elapsed() < grace {
            if let Some(s) = self.try_exit() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        self.kill()
    }
}

impl Drop for WorkerProcess {
    fn drop(&mut self) {
        if self.try_exit().is_none() {
            self.kill();
        }
        // SAFETY: our own descriptor, closed once.
        unsafe { libc::close(self.pidfd) };
    }
}

/// Pins the calling thread (the process's main thread, for a single-threaded worker) to
/// logical CPU `cpu`, for latency measurements on fixed cores.
pub fn pin_to_cpu(cpu: usize) -> Result<(), RuntimeError> {
    if cpu >= libc::CPU_SETSIZE as usize {
        return Err(RuntimeError::Transport(format!("cpu {cpu} is past CPU_SETSIZE")));
    }
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes within it (cpu checked).
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc != 0 {
        return Err(RuntimeError::Transport(format!("pinning to cpu {cpu}: {}", std::io::Error::last_os_error())));
    }
    Ok(())
}

/// A `ppoll` entry that watches `fd` for readability.
pub fn watch(fd: i32) -> libc::pollfd {
    libc::pollfd { fd, events: libc::POLLIN, revents: 0 }
}

/// Waits until one of `fds` is readable or `timeout` passes; each entry's `revents` then says
/// whether its descriptor is ready. An interrupting signal returns early with none ready.
pub fn poll_readable(fds: &mut [libc::pollfd], timeout: Duration) -> Result<(), RuntimeError> {
    fds.iter_mut().for_each(|p| p.revents = 0);
    let ts =
        libc::timespec { tv_sec: timeout.as_secs() as libc::time_t, tv_nsec: timeout.subsec_nanos() as libc::c_long };
    // SAFETY: fds is a valid array of fds.len() entries.
    let n = unsafe { libc::ppoll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, &ts, std::ptr::null()) };
    if n < 0 {
        let err = std::io::Error::last_os_error();
        if err.kind() == std::io::ErrorKind::Interrupted {
            fds.iter_mut().for_each(|p| p.revents = 0);
            return Ok(());
        }
        return Err(RuntimeError::Transport(format!("ppoll: {err}")));
    }
    Ok(())
}

/// A worker's parent-death signal. Not SIGTERM, which the learner sends to stop a worker in
/// order: this one says the learner is dying, so the worker waits for it to be gone before
/// it removes what it left in shared memory (Linux sends it when the spawning thread ends,
/// while the learner's other threads may still hold its iceoryx2 node alive).
pub const LEARNER_DEATH_SIGNAL: libc::c_int = libc::SIGUSR2;

static TERMINATION: AtomicBool = AtomicBool::new(false);
static LEARNER_DIED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_termination(signal: libc::c_int) {
    if signal == LEARNER_DEATH_SIGNAL {
        LEARNER_DIED.store(true, Ordering::SeqCst);
    }
    TERMINATION.store(true, Ordering::SeqCst);
}

/// True once [`LEARNER_DEATH_SIGNAL`] arrived (after [`install_termination_handler`]).
pub fn learner_died() -> bool {
    LEARNER_DIED.load(Ordering::SeqCst)
}

/// Waits up to `timeout` for process `pid` to have exited whole (every thread; its pidfd
/// readable). True if it has, or if it is already gone.
pub fn wait_for_exit(pid: u32, timeout: Duration) -> bool {
    // SAFETY: plain syscall.
    let fd = unsafe { libc::syscall(libc::SYS_pidfd_open, pid as libc::pid_t, 0) } as i32;
    if fd < 0 {
        return true;
    }
    let deadline = std::time::Instant::now() + timeout;
    let mut fds = [watch(fd)];
    let exited = loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        if poll_readable(&mut fds, left).is_err() || fds[0].revents != 0 {
            break fds[0].revents != 0;
        }
        if left.is_zero() {
            break false;
        }
    };
    // SAFETY: our own descriptor.
    unsafe { libc::close(fd) };
    exited
}

/// Installs the SIGINT/SIGTERM (and [`LEARNER_DEATH_SIGNAL`]) handler that sets
/// [`termination_requested`] (no SA_RESTART, so a blocking wait returns early). Safe to call
/// more than once.
pub fn install_termination_handler() {
    // SAFETY: the handler only stores to an atomic.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_termination as *const () as usize;
        libc::sigemptyset(&mut action.sa_mask);
        action.sa_flags = 0;
        libc::sigaction(libc::SIGINT, &action, std::ptr::null_mut());
        libc::sigaction(libc::SIGTERM, &action, std::ptr::null_mut());
        libc::sigaction(LEARNER_DEATH_SIGNAL, &action, std::ptr::null_mut());
    }
}

/// True once SIGINT or SIGTERM arrived (after [`install_termination_handler`]).
pub fn termination_requested() -> bool {
    TERMINATION.load(Ordering::SeqCst)
}

/// The process's parent pid.
pub fn parent_pid() -> u32 {
    // SAFETY: plain syscall.
    unsafe { libc::getppid() as u32 }
}
