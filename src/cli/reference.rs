//! docs/cli.md, generated from the clap definitions so the page cannot drift from the
//! binary: a test compares the page with [`markdown`] and fails when it is stale
//! (`STEREOFLOW_BLESS=1 cargo test --test it cli_reference` rewrites it).

use clap::{Arg, ArgAction, Command, CommandFactory};

use super::Cli;

/// The whole reference page: global options, then each command with its usage, every
/// option and its examples.
pub fn markdown() -> String {
    let cli = Cli::command();
    let mut out = String::from(
        "# Command-line reference\n\n\
         Generated from the option definitions (`src/cli/`); `stereoflow <command> --help` \
         prints the same text.\n\n",
    );
    out += "## Global options\n\n";
    out += &options_table(cli.get_arguments().filter(|a| a.is_global_set()));
    for sub in cli.get_subcommands() {
        out += &command_section(sub, &cli);
    }
    out
}

fn command_section(cmd: &Command, top: &Command) -> String {
    let name = cmd.get_name();
    let mut out = format!("\n## `stereoflow {name}`\n\n");
    if let Some(about) = cmd.get_about() {
        out += &format!("{about}\n\n");
    }
    let mut usage = cmd.clone().bin_name(format!("{} {name}", top.get_name()));
    out += &format!(
        "```text\n{}\n```\n\n",
        usage
            .render_usage()
            .to_string()
            .trim_start_matches("Usage: ")
    );
    let positionals: Vec<&Arg> = cmd.get_positionals().collect();
    if !positionals.is_empty() {
        out += "Arguments:\n\n";
        out += &options_table(positionals.into_iter());
        out += "\n";
    }
    out += "Options:\n\n";
    out += &options_table(
        cmd.get_arguments()
            .filter(|a| !a.is_positional() && !a.is_global_set() && a.get_id() != "help"),
    );
    if let Some(after) = cmd.get_after_help() {
        let text = after.to_string();
        let (examples, notes) = text.split_once("\n\n").unwrap_or((&text, ""));
        out += &format!(
            "\n```sh\n{}\n```\n",
            examples.trim_start_matches("Examples:\n").trim_end()
        );
        if !notes.trim().is_empty() {
            out += &format!("\n{}\n", notes.trim());
        }
    }
    out
}

fn options_table<'a>(args: impl Iterator<Item = &'a Arg>) -> String {
    let mut out = String::from("| option | meaning |\n|---|---|\n");
    for a in args {
        out += &format!("| {} | {} |\n", flag_cell(a), help_cell(a));
    }
    out
}

fn flag_cell(a: &Arg) -> String {
    let value = a.get_value_names().map(|v| {
        v.iter()
            .map(|n| n.to_string())
            .collect::<Vec<_>>()
            .join(" ")
    });
    let takes_value = !matches!(
        a.get_action(),
        ArgAction::SetTrue
            | ArgAction::SetFalse
            | ArgAction::Count
            | ArgAction::Help
            | ArgAction::Version
    );
    let mut names = Vec::new();
    if let Some(s) = a.get_short() {
        names.push(format!("-{s}"));
    }
    if let Some(l) = a.get_long() {
        names.push(format!("--{l}"));
    }
    let value = value.filter(|_| takes_value).unwrap_or_default();
    let cell = if names.is_empty() {
        value
    } else if value.is_empty() {
        names.join(", ")
    } else {
        format!("{} {value}", names.join(", "))
    };
    format!("`{}`", cell.replace('|', "\\|"))
}

fn help_cell(a: &Arg) -> String {
    let mut text = a
        .get_long_help()
        .or(a.get_help())
        .map(|h| h.to_string())
        .unwrap_or_default()
        .replace('\n', " ");
    // clap drops a one-line help's final period; the table's cells are sentences.
    if !text.is_empty() && !text.ends_with(['.', ')', ':']) {
        text.push('.');
    }
    let possible: Vec<String> = a
        .get_possible_values()
        .iter()
        .filter(|v| !v.is_hide_set())
        .map(|v| format!("`{}`", v.get_name()))
        .collect();
    let takes_value = !matches!(
        a.get_action(),
        ArgAction::SetTrue | ArgAction::SetFalse | ArgAction::Count
    );
    if takes_value && !possible.is_empty() {
        text += &format!(" Values: {}.", possible.join(", "));
    }
    let defaults: Vec<String> = a
        .get_default_values()
        .iter()
        .map(|v| v.to_string_lossy().into_owned())
        .collect();
    if takes_value && !defaults.is_empty() {
        text += &format!(" Default: `{}`.", defaults.join(","));
    }
    text.trim().replace('|', "\\|")
}
