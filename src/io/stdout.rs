//! Writing a command's result to standard output.

use anyhow::Result;

/// Prints to standard output. A closed pipe (`stereoflow eval ... | head`) ends the
/// process as it ends other Unix tools, by SIGPIPE, quietly; any other failure
/// (a full disk) is an error.
pub fn print(text: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|_| out.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {
            let _ = signal_hook::low_level::emulate_default_handler(signal_hook::consts::SIGPIPE);
            std::process::exit(141)
        }
        Err(e) => Err(anyhow::anyhow!("standard output: {e}")),
    }
}
