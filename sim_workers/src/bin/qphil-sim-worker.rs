//! The simulator worker process; the runtime starts it (see `sim_workers::worker`).
fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    std::process::exit(sim_workers::worker::main_with_args(&args));
}
