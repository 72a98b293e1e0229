//! Parsers of option values shared by several commands.

use anyhow::{bail, Context, Result};

pub fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (k, n) = s
        .split_once('/')
        .with_context(|| format!("--shard {s:?}: expected K/N, e.g. 0/4"))?;
    let k: usize = k
        .trim()
        .parse()
        .with_context(|| format!("--shard {s:?}: K is not a number"))?;
    let n: usize = n
        .trim()
        .parse()
        .with_context(|| format!("--shard {s:?}: N is not a number"))?;
    if n == 0 || k >= n {
        bail!("--shard {s:?}: need 0 <= K < N");
    }
    Ok((k, n))
}
