//! docs/safety.md promises the fault table and the stop categories: it must be the one in
//! exo-ipc-types (code, name, reaction), row for row.

use exo_ipc_types::{Fault, Reaction};

const SAFETY_MD: &str = include_str!("../../docs/safety.md");

/// The rows of the table under `heading`, split into trimmed cells (header and rule skipped).
fn table(heading: &str) -> Vec<Vec<String>> {
    let after = SAFETY_MD.split_once(heading).unwrap_or_else(|| panic!("no {heading:?} in docs/safety.md")).1;
    after
        .lines()
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .skip(2)
        .map(|l| l.trim_matches('|').split(" | ").map(|c| c.trim().to_owned()).collect())
        .collect()
}

fn reaction_text(r: Reaction) -> String {
    match r.stop_category() {
        Some(c) => format!("{} (category {c})", r.name()),
        None => r.name().to_owned(),
    }
}

#[test]
fn the_fault_table_in_safety_md_is_the_one_in_exo_ipc_types() {
    let rows = table("\n## Faults\n");
    assert_eq!(rows.len(), Fault::ALL.len(), "one row per fault");
    for (row, f) in rows.iter().zip(Fault::ALL) {
        assert_eq!(row[0], f.to_raw().to_string(), "{row:?}");
        assert_eq!(row[1], format!("`{}`", f.name()), "code {}", row[0]);
        assert_eq!(row[row.len() - 2], reaction_text(f.reaction()), "{}: the reaction", f.name());
    }
}

#[test]
fn the_reactions_table_gives_each_reaction_its_stop_category() {
    let rows = table("\n## Reactions\n");
    for r in [Reaction::Cut, Reaction::Ramp, Reaction::Hold, Reaction::Transparent] {
        let row = rows.iter().find(|row| row[0] == format!("**{}**", r.name())).expect("a row per reaction");
        let category = r.stop_category().map_or("not a stop".to_owned(), |c| format!("stop category {c}"));
        assert_eq!(row[1], category, "{}", r.name());
    }
}

/// Every `.rs` file under `dir`, recursively, but `skip`.
fn sources(dir: &std::path::Path, skip: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.starts_with(skip) {
            continue;
        }
        if p.is_dir() {
            sources(&p, skip, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// ARCHITECTURE.md: of the libraries only exo-daemon knows threads, priorities, signals and
/// systemd. Their code (comments aside) names none of the calls that would.
#[test]
fn the_libraries_know_no_threads_priorities_signals_or_systemd() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut files = Vec::new();
    for lib in ["daemon/control/src", "drivers/src", "ipc-types/src", "log/src"] {
        sources(&root.join(lib), &root.join("drivers/src/bin"), &mut files);
    }
    assert!(files.len() > 20, "the libraries' sources: {files:?}");
    const CALLS: [&str; 8] = [
        "thread::spawn",
        "thread::Builder",
        "thread_priority",
        "sched_setscheduler",
        "sigaction",
        "signal_hook",
        "sd_notify",
        "NOTIFY_SOCKET",
    ];
    let mut found = Vec::new();
    for f in &files {
        for (n, line) in std::fs::read_to_string(f).unwrap().lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            found.extend(CALLS.iter().filter(|c| code.contains(*c)).map(|c| format!("{}:{}: {c}", f.display(), n + 1)));
        }
    }
    assert!(found.is_empty(), "{found:#?}");
}
