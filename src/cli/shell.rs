//! `skyfix completions SHELL` and `skyfix man`: shell completion scripts and man pages,
//! generated from the command definitions themselves, so they cannot drift from `--help`.

use std::path::PathBuf;

use clap::CommandFactory;
use skyfix::{Error, Result};

/// `skyfix completions`
#[derive(Debug, clap::Args)]
pub struct CompletionsArgs {
    /// bash, zsh, fish, elvish or powershell.
    #[arg(value_enum)]
    shell: clap_complete::Shell,
}

pub fn completions(a: CompletionsArgs) -> Result<()> {
    let mut cmd = super::Cli::command();
    let mut out = std::io::stdout().lock();
    clap_complete::generate(a.shell, &mut cmd, "skyfix", &mut out);
    Ok(())
}

/// `skyfix man`
#[derive(Debug, clap::Args)]
pub struct ManArgs {
    /// Write a page per command into DIR (skyfix.1, skyfix-build.1, ...) instead of
    /// skyfix.1 on stdout.
    #[arg(long, value_name = "DIR")]
    out_dir: Option<PathBuf>,
}

pub fn man(a: ManArgs) -> Result<()> {
    let cmd = super::Cli::command();
    match a.out_dir {
        None => clap_mangen::Man::new(cmd).render(&mut std::io::stdout().lock())?,
        Some(dir) => {
            if !dir.is_dir() {
                return Err(Error::Output {
                    path: dir,
                    why: "is not a folder".into(),
                });
            }
            clap_mangen::generate_to(cmd, &dir).map_err(|e| Error::Output {
                path: dir.clone(),
                why: format!("cannot write the pages: {e}"),
            })?
        }
    }
    Ok(())
}
