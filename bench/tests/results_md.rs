//! bench/RESULTS.md's generated part (the summary table and the wake phases) is what
//! `exo-bench report` makes of the checked-in bench/results.json, so no figure in it is typed
//! by hand; regenerate both with `BENCH_PUBLISH=1 bench/run.sh` (or `exo-bench report --publish`
//! on a bench/out of one run).

use exo_bench::summary::{replace_generated, KEYS};

const RESULTS_MD: &str = include_str!("../RESULTS.md");
const RESULTS_JSON: &str = include_str!("../results.json");

#[test]
fn the_generated_part_of_results_md_is_made_from_results_json() {
    let results: serde_json::Value = serde_json::from_str(RESULTS_JSON).expect("bench/results.json is JSON");
    let regenerated = replace_generated(RESULTS_MD, &results).expect("RESULTS.md has a generated part");
    if regenerated != RESULTS_MD {
        let first = RESULTS_MD.lines().zip(regenerated.lines()).find(|(a, b)| a != b);
        panic!(
            "RESULTS.md differs from what `exo-bench report` makes of bench/results.json; first difference: {first:?}"
        );
    }
}

#[test]
fn every_figure_of_the_summary_is_in_the_table_with_its_goal() {
    let results: serde_json::Value = serde_json::from_str(RESULTS_JSON).unwrap();
    let table = exo_bench::summary::table(&results);
    for &(key, _, _, goal) in KEYS {
        let row =
            table.lines().find(|l| l.starts_with(&format!("| `{key}` |"))).unwrap_or_else(|| panic!("no row {key}"));
        if let Some(g) = goal {
            let shown = g.replace("<=", "≤").replace(">=", "≥");
            assert!(row.contains(&format!("| {shown} |")), "{key}: goal {shown} not beside the figure: {row}");
        }
    }
}
