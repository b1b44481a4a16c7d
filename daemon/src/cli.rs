//! What `sonicd` and `sonicctl` share at the command line: argument errors as one line with exit
//! status 2, the log's verbosity, and where the iceoryx2 config is found.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use tracing_subscriber::filter::{LevelFilter, Targets};
use tracing_subscriber::prelude::*;

/// Exit status for input that makes no sense (arguments, config, a log replay cannot use).
pub const BAD_INPUT: u8 = 2;

/// Parses the command line of `T`. A bad one ends the process with one line naming what is wrong
/// and status [`BAD_INPUT`]; `--help` and `--version` print as usual.
pub fn parse<T: clap::Parser>(bin: &str) -> T {
    T::try_parse().unwrap_or_else(|e| {
        if !e.use_stderr() {
            e.exit();
        }
        let text = e.render().to_string();
        let mut line = first_paragraph(&text);
        // "--sim is required" alone does not say by what: clap's usage line shows it.
        if e.kind() == clap::error::ErrorKind::MissingRequiredArgument
            && let Some(usage) = text.lines().find_map(|l| l.strip_prefix("Usage: "))
        {
            line += &format!(" (as in: {usage})");
        }
        eprintln!("{bin}: {line}");
        std::process::exit(i32::from(BAD_INPUT))
    })
}

/// clap's message without its usage and tips: the lines before the first blank one, joined.
fn first_paragraph(text: &str) -> String {
    let lines: Vec<&str> = text
        .lines()
        .take_while(|l| !l.trim().is_empty())
        .map(str::trim)
        .collect();
    lines.join(" ").trim_start_matches("error: ").to_owned()
}

/// How much `sonicd` logs.
#[derive(clap::Args, Debug, Clone, Copy)]
pub struct Verbosity {
    /// Warnings and errors only.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
    /// Per-event lines too (-v: debug, -vv: trace). Without -q or -v, `RUST_LOG` sets the filter
    /// (`debug`, `sonicd=debug,info`, ...); by default, info.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
}

impl Verbosity {
    /// Logs to stderr at the chosen level, in colour only on a terminal and without `NO_COLOR`.
    /// A `RUST_LOG` that does not parse is an error naming it.
    pub fn init_logging(self) -> anyhow::Result<()> {
        let level = |l: LevelFilter| Targets::new().with_default(l);
        let filter = match (self.quiet, self.verbose) {
            (true, _) => level(LevelFilter::WARN),
            (false, 1) => level(LevelFilter::DEBUG),
            (false, 2..) => level(LevelFilter::TRACE),
            (false, 0) => match std::env::var("RUST_LOG") {
                Ok(text) if !text.trim().is_empty() => text
                    .parse()
                    .map_err(|e| anyhow::anyhow!("RUST_LOG = {text:?}: {e}"))?,
                _ => level(LevelFilter::INFO),
            },
        };
        let stderr = std::io::stderr();
        let ansi = stderr.is_terminal() && std::env::var_os("NO_COLOR").is_none();
        tracing_subscriber::registry()
            .with(
                tracing_subscriber::fmt::layer()
                    .with_writer(std::io::stderr)
                    .with_target(false)
                    .with_ansi(ansi),
            )
            .with(filter)
            .init();
        Ok(())
    }
}

/// Where the install puts the iceoryx2 config (the systemd unit passes it with `--ipc-config`);
/// the environment variable `SONICD_IPC_CONFIG` moves it.
pub const INSTALLED_IPC_CONFIG: &str = "/etc/sonicd/iceoryx2.toml";

/// Where the install puts sonicd's config (the unit passes it with `--config`); the environment
/// variable `SONICD_CONFIG` moves it.
pub const INSTALLED_CONFIG: &str = "/etc/sonicd/sonicd.toml";

/// `flag` when given, else the installed file (at `installed`, or where the environment variable
/// `env` says) when there is one.
fn flag_or_installed(flag: Option<&Path>, env: &str, installed: &str) -> Option<PathBuf> {
    flag.map(Path::to_path_buf).or_else(|| {
        let path = std::env::var_os(env).map_or_else(|| PathBuf::from(installed), PathBuf::from);
        path.is_file().then_some(path)
    })
}

/// The iceoryx2 config file `sonicd` and `sonicctl` both use: `--ipc-config` when given, else the
/// installed file when there is one; None means the embedded `config/iceoryx2.toml`
/// ([`sonic_ipc::node`]). The same lookup in both, so that `sonicctl` finds a daemon started by
/// the unit without being told where its config is.
pub fn ipc_config(flag: Option<&Path>) -> Option<PathBuf> {
    flag_or_installed(flag, "SONICD_IPC_CONFIG", INSTALLED_IPC_CONFIG)
}

/// The config file `sonicctl` checks its commands against: `--config` when given, else the
/// installed one when there is one; None means the embedded defaults.
pub fn installed_config(flag: Option<&Path>) -> Option<PathBuf> {
    flag_or_installed(flag, "SONICD_CONFIG", INSTALLED_CONFIG)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clap_error_becomes_its_first_paragraph() {
        let text = "error: unexpected argument '--x' found\n\n  tip: to pass '--x' as a value, \
                    use '-- --x'\n\nUsage: sonicd [OPTIONS]\n";
        assert_eq!(first_paragraph(text), "unexpected argument '--x' found");
        let text = "error: the following required arguments were not provided:\n  --sim\n\n\
                    Usage: x\n";
        assert_eq!(
            first_paragraph(text),
            "the following required arguments were not provided: --sim"
        );
    }
}
