//! The `lieposenet` command line: train, eval, predict, synth, report, export, bench.
//! Parsing and dispatch only; each subcommand lives in `cli/`.

mod cli;

use clap::Parser;

fn main() {
    lieposenet::memory::tune_allocator();
    if let Err(e) = cli::dispatch(cli::Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
