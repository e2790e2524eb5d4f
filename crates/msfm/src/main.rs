//! `msfm`: train, sample, report on and benchmark flow-matching policies.
//!
//! Every error ends the process with exit code 2 and one message naming the file, key or value
//! at fault; nothing here panics on user input.

use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use clap::{Parser, ValueEnum};

/// `eprintln!` that never panics: a message stderr cannot take (closed, full) is dropped, and
/// the exit code still tells the outcome.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

mod bench;
mod cli;
mod commands;

use cli::{Cli, Command, DeviceKind};

/// Keeps freed memory in the process rather than handing it back to the kernel at once.
///
/// glibc serves every block above a threshold (128 KiB at first) with its own `mmap`, unmaps it
/// when freed, and trims the heap whenever its free top passes 128 KiB. The host U-Net passes
/// allocate and free buffers of a few MB at every layer, so each one cost fresh page faults
/// and, with two threads, an `munmap` whose TLB shootdown stalled the other core: two threads
/// trained no faster than one. Blocks up to 32 MiB (glibc's largest threshold) now come from
/// the heap, which keeps up to 1 GiB of free space.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    // SAFETY: `mallopt` only sets allocator parameters, and it runs before any other thread.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

fn main() -> ExitCode {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    keep_freed_memory();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        // The reader of stdout has gone (`msfm inspect … | head`): it has what it wanted.
        Err(e)
            if e.downcast_ref::<std::io::Error>()
                .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe) =>
        {
            ExitCode::SUCCESS
        }
        Err(e) => {
            say!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// Prints `text` and a newline on stdout, flushed. A closed pipe surfaces as a `BrokenPipe`
/// error that `main` ends on quietly; any other failure (a full disk) is an error.
pub(crate) fn emit(text: impl std::fmt::Display) -> Result<()> {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    let written = writeln!(out, "{text}").and_then(|()| out.flush());
    match written {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Err(e.into()),
        other => other.context("writing to stdout"),
    }
}

/// The device for `kind`, falling back to `$MSFM_DEVICE` and then flex.
pub(crate) fn device(kind: Option<DeviceKind>) -> Result<Device> {
    let kind = match kind {
        Some(k) => k,
        None => match std::env::var("MSFM_DEVICE") {
            Ok(v) => DeviceKind::from_str(&v, true).map_err(|_| {
                anyhow::anyhow!("MSFM_DEVICE = {v:?}: expected flex, ndarray, cuda or wgpu")
            })?,
            Err(_) => DeviceKind::Flex,
        },
    };
    #[allow(deprecated)]
    match kind {
        DeviceKind::Flex => Ok(Device::flex()),
        DeviceKind::Ndarray => Ok(Device::ndarray()),
        #[cfg(feature = "cuda")]
        DeviceKind::Cuda => Ok(Device::cuda(0)),
        #[cfg(feature = "wgpu")]
        DeviceKind::Wgpu => Ok(Device::wgpu(Default::default())),
        #[allow(unreachable_patterns)]
        other => bail!(
            "--device {other:?}: this msfm was built without that backend (rebuild with --features {})",
            format!("{other:?}").to_lowercase()
        ),
    }
}

fn run(cli: Cli) -> Result<()> {
    if let Some(threads) = cli.threads {
        // Before any kernel runs, so the global pool is this one and not rayon's default.
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global()
            .with_context(|| format!("--threads {threads}"))?;
    }
    match cli.command {
        Command::Train(args) => commands::train::run(args),
        Command::Study(args) => commands::study::run(args),
        Command::Sample(args) => commands::sample::run(args),
        Command::Inspect(args) => commands::inspect::run(args),
        Command::Report(args) => commands::report::run(args),
        Command::Export(args) => commands::export::run(args),
        Command::Eval(command) => commands::eval::run(command),
        Command::Serve(args) => commands::serve::run(args),
        Command::Sim(command) => commands::sim::run(command),
        Command::Bench(args) => bench::run(args),
    }
}
