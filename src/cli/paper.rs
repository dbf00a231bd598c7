//! `facecal paper …` and, until the full pipeline lands, `facecal demo`.

use clap::{Args, Subcommand};

/// `facecal paper` subcommands.
#[derive(Subcommand, Debug)]
pub enum PaperCommand {
    /// Supplement Section 3: the linear examples (Tables 1-6, Figures 1-4).
    Linear(LinearArgs),
}

/// Arguments of `facecal paper linear`.
#[derive(Args, Debug)]
pub struct LinearArgs {
    /// Print JSON instead of tables.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `facecal demo`.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Print JSON instead of tables.
    #[arg(long)]
    pub json: bool,
}

/// Runs a `paper` subcommand.
pub fn run(cmd: PaperCommand) -> anyhow::Result<()> {
    match cmd {
        PaperCommand::Linear(a) => {
            let _ = a.json;
            println!("paper linear: not yet");
            Ok(())
        }
    }
}

/// Runs `facecal demo`.
pub fn run_demo(a: DemoArgs) -> anyhow::Result<()> {
    run(PaperCommand::Linear(LinearArgs { json: a.json }))
}
