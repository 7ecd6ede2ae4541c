//! `vpr`: visual place recognition from the command line.

mod models;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "vpr", version, about = "Visual place recognition: where was this photo taken?")]
struct Cli {
    /// vpr home directory (weights, ONNX Runtime, labels). Default: $VPR_HOME or ~/.local/share/vpr.
    #[arg(long, global = true, env = "VPR_HOME")]
    home: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Fetch, verify and list pretrained models.
    Models {
        #[command(subcommand)]
        cmd: models::ModelsCmd,
    },
}

fn main() {
    let cli = Cli::parse();
    let home = cli.home.clone().unwrap_or_else(vpr_backbone::store::default_home);
    let r: Result<()> = match cli.cmd {
        Cmd::Models { cmd } => models::run(&home, cmd),
    };
    if let Err(e) = r {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
