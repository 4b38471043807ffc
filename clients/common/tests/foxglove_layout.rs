//! docs/foxglove-layout.json, the Foxglove layout of the paper's panels, against the schemas
//! the logger embeds: every panel it places is configured and every one configured is placed,
//! and every topic and message path a panel reads exists in the schema of its topic, ending on
//! a value the panel can show (a number for a plot).

use exo_client_common::json::{self, EVENTS_TOPIC, GAPS_TOPIC, STATE_TOPIC};
use serde_json::Value;

fn layout() -> Value {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/foxglove-layout.json"))
        .expect("docs/foxglove-layout.json");
    serde_json::from_str(&text).expect("the layout is JSON")
}

fn schema_of_topic(topic: &str) -> Option<Value> {
    match topic {
        STATE_TOPIC => Some(json::state_schema()),
        EVENTS_TOPIC => Some(json::event_schema()),
        GAPS_TOPIC => Some(json::gap_schema()),
        _ => None,
    }
}

/// The schema node a Foxglove message path (`topic.field[0].field`) reaches, or why it reaches
/// none. Only the path elements the layout needs are understood: `.name` and `[index]`.
fn resolve(path: &str) -> Result<Value, String> {
    let (topic, mut rest) = path.split_once('.').unwrap_or((path, ""));
    let mut node = schema_of_topic(topic).ok_or_else(|| format!("no topic {topic:?} in the log"))?;
    while !rest.is_empty() {
        if let Some(after) = rest.strip_prefix('[') {
            let (index, after) = after.split_once(']').ok_or_else(|| format!("unclosed [ in {path}"))?;
            index.parse::<usize>().map_err(|_| format!("index {index:?} in {path}"))?;
            if node["type"] != "array" {
                return Err(format!("{path}: [{index}] on a non-array"));
            }
            node = node["items"].clone();
            rest = after.strip_prefix('.').unwrap_or(after);
        } else {
            let end = rest.find(['.', '[']).unwrap_or(rest.len());
            let name = &rest[..end];
            node = node["properties"].get(name).cloned().ok_or_else(|| format!("{path}: no field {name:?}"))?;
            rest = rest[end..].strip_prefix('.').unwrap_or(&rest[end..]);
        }
    }
    Ok(node)
}

/// Every panel id placed in the mosaic tree.
fn placed(node: &Value, out: &mut Vec<String>) {
    match node {
        Value::String(id) => out.push(id.clone()),
        Value::Object(split) => {
            placed(&split["first"], out);
            placed(&split["second"], out);
        }
        other => panic!("not a mosaic node: {other}"),
    }
}

#[test]
fn every_panel_is_placed_and_every_path_it_reads_is_in_the_schemas() {
    let layout = layout();
    let config = layout["configById"].as_object().expect("configById");
    let mut ids = Vec::new();
    placed(&layout["layout"], &mut ids);
    ids.sort();
    let mut configured: Vec<String> = config.keys().cloned().collect();
    configured.sort();
    assert_eq!(ids, configured, "placed panels = configured panels");

    let mut checked = Vec::new();
    for (id, panel) in config {
        let kind = id.split('!').next().unwrap_or_default();
        let paths: Vec<&str> = match kind {
            "Plot" | "StateTransitions" => {
                panel["paths"].as_array().expect("paths").iter().map(|p| p["value"].as_str().expect("value")).collect()
            }
            "RawMessages" => vec![panel["topicPath"].as_str().expect("topicPath")],
            other => panic!("{id}: a panel kind the test does not know: {other}"),
        };
        assert!(!paths.is_empty(), "{id} reads nothing");
        for path in paths {
            let node = resolve(path).unwrap_or_else(|e| panic!("{id}: {e}"));
            let ty = node["type"].as_str().unwrap_or_default().to_owned();
            match kind {
                "Plot" => assert!(ty == "number" || ty == "integer", "{id}: {path} is {ty}, not a number"),
                "StateTransitions" => assert!(["string", "integer", "boolean"].contains(&ty.as_str()), "{id}: {path}"),
                _ => assert_eq!(ty, "object", "{id}: {path} is a whole message"),
            }
            checked.push(path.to_owned());
        }
    }
    // The paper's panels: tracking, error, torque, the observers, interaction, faults.
    for needed in [
        "exo/state.joints[0].q",
        "exo/state.joints[0].q_r",
        "exo/state.joints[0].e1",
        "exo/state.joints[0].torque_command",
        "exo/state.joints[0].z0_hat",
        "exo/state.joints[0].eta0_hat",
        "exo/state.joints[0].deflection",
        "exo/state.fault_bits",
        "exo/events",
    ] {
        assert!(checked.iter().any(|p| p == needed), "the layout shows {needed}");
    }
}

#[test]
fn a_path_the_schemas_lack_is_refused() {
    assert!(resolve("exo/state.joints[0].q").is_ok());
    assert!(resolve("exo/state.joints[0].q_r[0]").is_err(), "q_r is a number, not an array");
    assert!(resolve("exo/state.joints.q").is_err(), "joints needs an index");
    assert!(resolve("exo/state.joints[0].tau").is_err());
    assert!(resolve("/exo/state.sequence").is_err(), "the topic has no leading slash");
}
