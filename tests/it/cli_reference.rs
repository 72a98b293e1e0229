//! docs/cli.md is the generated reference of every command and option: it must equal what
//! the binary's clap definitions produce now.

use std::path::Path;

#[test]
fn docs_cli_md_is_current() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/cli.md");
    let want = stereoflow::cli::reference::markdown();
    if std::env::var_os("STEREOFLOW_BLESS").is_some() {
        std::fs::write(&path, &want).unwrap();
    }
    let have = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(have == want, "docs/cli.md is stale: run `STEREOFLOW_BLESS=1 cargo test --test it cli_reference` and commit it");
}
