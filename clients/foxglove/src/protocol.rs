//! The Foxglove WebSocket protocol (`foxglove.websocket.v1`) as far as exo-foxglove speaks it:
//! what the server sends (`serverInfo`, `advertise`, `status`, `parameterValues`, binary Message
//! Data) and the client operations it takes (`subscribe`, `unsubscribe`, `getParameters`, and
//! `setParameters`, which is refused: the `parameters` capability is read-only). Anything else
//! a client sends is a [`ClientError`], which the connection answers with an error `status`.
//!
//! The parameters are exod's gains as `exoctl get-gains` shows them (exod's answer to a
//! `get_gains`, never the configuration file): `joint0.active` (the law driving joint 0, a
//! string) and `joint0.<law>.<gain>` (a number, SI) for every law's gains, e.g.
//! `joint0.pd.kp1`.
//!
//! The channels are fixed: exod's state and events as the log writes them (the schemas of
//! [`exo_client_common::json`], one source for the log and the live view) and its faults as
//! `foxglove.Log`.

use serde::Deserialize;
use serde_json::{json, Value};

use exo_ipc_types::{Controller, GainId, JointGains};

use exo_client_common::json::{
    event_schema, log_schema, state_schema, EVENTS_TOPIC, EVENT_SCHEMA_NAME, LOG_SCHEMA_NAME, STATE_SCHEMA_NAME,
    STATE_TOPIC,
};

/// The WebSocket subprotocol a client must offer.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";

/// Topic of the fault log (`foxglove.Log`).
pub const FAULTS_TOPIC: &str = "exo/faults";

/// Opcode of a binary Message Data frame (server to client).
pub const OP_MESSAGE_DATA: u8 = 0x01;

/// `status` levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// 0.
    Info = 0,
    /// 1.
    Warning = 1,
    /// 2.
    Error = 2,
}

/// One of the channels exo-foxglove advertises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    /// `exo/state`, `exo.StateSample`.
    State,
    /// `exo/events`, `exo.Event`.
    Events,
    /// `exo/faults`, `foxglove.Log`.
    Faults,
}

impl Channel {
    /// Every channel.
    pub const ALL: [Channel; 3] = [Channel::State, Channel::Events, Channel::Faults];

    /// The channel id advertised (stable across runs, so a client's cached schema stays right).
    pub const fn id(self) -> u32 {
        match self {
            Channel::State => 1,
            Channel::Events => 2,
            Channel::Faults => 3,
        }
    }

    /// The channel of an advertised id.
    pub fn from_id(id: u64) -> Option<Channel> {
        Channel::ALL.into_iter().find(|c| u64::from(c.id()) == id)
    }

    /// Index into per-channel tables.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Its topic.
    pub const fn topic(self) -> &'static str {
        match self {
            Channel::State => STATE_TOPIC,
            Channel::Events => EVENTS_TOPIC,
            Channel::Faults => FAULTS_TOPIC,
        }
    }

    fn schema_name(self) -> &'static str {
        match self {
            Channel::State => STATE_SCHEMA_NAME,
            Channel::Events => EVENT_SCHEMA_NAME,
            Channel::Faults => LOG_SCHEMA_NAME,
        }
    }

    fn schema(self) -> Value {
        match self {
            Channel::State => state_schema(),
            Channel::Events => event_schema(),
            Channel::Faults => log_schema(),
        }
    }
}

/// The `serverInfo` message: one optional capability, `parameters` (read: exod's gains; a
/// `setParameters` is refused), and no client publishing, services or time.
pub fn server_info(prefix: &str, session_id: &str) -> String {
    json!({
        "op": "serverInfo",
        "name": "exo-foxglove",
        "capabilities": ["parameters"],
        "metadata": {"prefix": prefix, "state_type": exo_ipc_types::StateSample::TYPE_NAME},
        "sessionId": session_id,
    })
    .to_string()
}

/// The `advertise` message of every channel: JSON messages with their JSON Schema.
pub fn advertise() -> String {
    let channels: Vec<Value> = Channel::ALL
        .iter()
        .map(|c| {
            json!({
                "id": c.id(),
                "topic": c.topic(),
                "encoding": "json",
                "schemaName": c.schema_name(),
                "schema": c.schema().to_string(),
                "schemaEncoding": "jsonschema",
            })
        })
        .collect();
    json!({"op": "advertise", "channels": channels}).to_string()
}

/// A `status` message.
pub fn status(level: Level, message: &str) -> String {
    json!({"op": "status", "level": level as u8, "message": message}).to_string()
}

/// A `status` message answering the request `id` (a `getParameters` or `setParameters` that
/// named one).
pub fn status_for(level: Level, message: &str, id: Option<&str>) -> String {
    let mut v = json!({"op": "status", "level": level as u8, "message": message});
    if let Some(id) = id {
        v["id"] = id.into();
    }
    v.to_string()
}

/// exod's gains as Foxglove parameters, in exod's order: per joint `jointN.active` (a string),
/// then `jointN.<law>.<gain>` (a number) for every law's gains.
pub fn parameters(joints: &[JointGains]) -> Vec<(String, Value)> {
    let name = |v: Result<&'static str, exo_ipc_types::UnknownValue>| {
        v.map_or_else(|e| format!("unknown{}", e.value), str::to_owned)
    };
    let mut out = Vec::new();
    for j in joints {
        out.push((format!("joint{}.active", j.joint), Value::from(name(j.active().map(Controller::name)))));
        for g in j.gains() {
            let law = name(g.controller().map(Controller::name));
            let gain = name(g.id().map(GainId::name));
            out.push((format!("joint{}.{law}.{gain}", j.joint), Value::from(g.value)));
        }
    }
    out
}

/// The `parameterValues` answer to a `getParameters` for `names` (empty: all) with `id`: the
/// named parameters exod has (a name it has not is left out).
pub fn parameter_values(params: &[(String, Value)], names: &[String], id: Option<&str>) -> String {
    let parameters: Vec<Value> = params
        .iter()
        .filter(|(n, _)| names.is_empty() || names.contains(n))
        .map(|(n, v)| json!({"name": n, "value": v}))
        .collect();
    let mut v = json!({"op": "parameterValues", "parameters": parameters});
    if let Some(id) = id {
        v["id"] = id.into();
    }
    v.to_string()
}

/// A binary Message Data frame: opcode, subscription id (u32 LE), receive time (u64 LE, ns),
/// the payload.
pub fn message_data(subscription: u32, receive_ns: u64, payload: &[u8]) -> Vec<u8> {
    let mut frame = Vec::with_capacity(13 + payload.len());
    frame.push(OP_MESSAGE_DATA);
    frame.extend_from_slice(&subscription.to_le_bytes());
    frame.extend_from_slice(&receive_ns.to_le_bytes());
    frame.extend_from_slice(payload);
    frame
}

/// One subscription of a `subscribe`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct Subscription {
    /// Chosen by the client.
    pub id: u32,
    /// An advertised channel id (u64 so that any number parses and an unknown one is named).
    pub channel_id: u64,
}

/// What a client asked for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ClientOp {
    /// `subscribe`.
    Subscribe(Vec<Subscription>),
    /// `unsubscribe`.
    Unsubscribe(Vec<u32>),
    /// `getParameters`: these names (empty: all), answered with this id.
    GetParameters {
        /// The names asked for.
        names: Vec<String>,
        /// The request's id, if it gave one.
        id: Option<String>,
    },
    /// `setParameters`: refused (read-only), answered with this id.
    SetParameters {
        /// The request's id, if it gave one.
        id: Option<String>,
    },
}

/// Why a client's message was refused (the text of the error `status` it gets).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClientError {
    /// Not JSON, or not an object with a string `op`.
    #[error("not a JSON object with a string \"op\": {0}")]
    NotJson(String),
    /// An op this server does not support (of the optional capabilities it declares only
    /// `parameters`).
    #[error(
        "unsupported op {0:?}: this server takes only \"subscribe\", \"unsubscribe\", \"getParameters\" and \"setParameters\" (refused: read-only)"
    )]
    UnknownOp(String),
    /// A known op with fields of the wrong shape.
    #[error("malformed {op:?}: {reason}")]
    Malformed {
        /// The op.
        op: &'static str,
        /// serde's words.
        reason: String,
    },
    /// A binary message (client publishing and services are not supported).
    #[error("binary messages are not supported: this server declares no clientPublish or services capability")]
    Binary,
    /// A message over the size limit.
    #[error("message too big: at most {limit} bytes")]
    TooBig {
        /// The limit, bytes.
        limit: usize,
    },
}

/// Parses a client's text message.
pub fn parse_client(text: &str) -> Result<ClientOp, ClientError> {
    #[derive(Deserialize)]
    struct Op {
        op: String,
    }
    #[derive(Deserialize)]
    struct Subscribe {
        subscriptions: Vec<Subscription>,
    }
    #[derive(Deserialize)]
    #[serde(rename_all = "camelCase")]
    struct Unsubscribe {
        subscription_ids: Vec<u32>,
    }
    #[derive(Deserialize)]
    #[serde(rename_all = "camelCase")]
    struct GetParameters {
        parameter_names: Vec<String>,
        id: Option<String>,
    }
    #[derive(Deserialize)]
    struct SetParameters {
        // Checked for its shape only: nothing is set.
        #[serde(rename = "parameters")]
        _parameters: Vec<Value>,
        id: Option<String>,
    }
    let value: Value = serde_json::from_str(text).map_err(|e| ClientError::NotJson(e.to_string()))?;
    let op = Op::deserialize(&value).map_err(|e| ClientError::NotJson(e.to_string()))?.op;
    let malformed = |op: &'static str| move |e: serde_json::Error| ClientError::Malformed { op, reason: e.to_string() };
    match op.as_str() {
        "subscribe" => {
            Ok(ClientOp::Subscribe(Subscribe::deserialize(&value).map_err(malformed("subscribe"))?.subscriptions))
        }
        "unsubscribe" => Ok(ClientOp::Unsubscribe(
            Unsubscribe::deserialize(&value).map_err(malformed("unsubscribe"))?.subscription_ids,
        )),
        "getParameters" => {
            let GetParameters { parameter_names, id } =
                GetParameters::deserialize(&value).map_err(malformed("getParameters"))?;
            Ok(ClientOp::GetParameters { names: parameter_names, id })
        }
        "setParameters" => {
            let SetParameters { id, .. } = SetParameters::deserialize(&value).map_err(malformed("setParameters"))?;
            Ok(ClientOp::SetParameters { id })
        }
        _ => Err(ClientError::UnknownOp(op)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_client_common::json::foxglove_schema_errors;

    #[test]
    fn every_channel_is_advertised_as_json_with_a_schema_foxglove_loads() {
        let adv: Value = serde_json::from_str(&advertise()).unwrap();
        assert_eq!(adv["op"], "advertise");
        let channels = adv["channels"].as_array().unwrap();
        assert_eq!(channels.len(), Channel::ALL.len());
        for (c, ch) in Channel::ALL.iter().zip(channels) {
            assert_eq!(ch["id"], c.id());
            assert_eq!(ch["topic"], c.topic());
            assert_eq!(ch["encoding"], "json");
            assert_eq!(ch["schemaEncoding"], "jsonschema");
            let schema: Value = serde_json::from_str(ch["schema"].as_str().unwrap()).unwrap();
            assert_eq!(schema["title"], ch["schemaName"]);
            assert_eq!(foxglove_schema_errors(&schema), Vec::<String>::new(), "{}", c.topic());
            assert_eq!(Channel::from_id(u64::from(c.id())), Some(*c));
        }
        // The log's topics and schemas: the layout of docs/foxglove-layout.json reads both.
        let by_topic = |t: &str| channels.iter().find(|c| c["topic"] == t).unwrap();
        for (topic, schema) in [("exo/state", state_schema()), ("exo/events", event_schema())] {
            assert_eq!(serde_json::from_str::<Value>(by_topic(topic)["schema"].as_str().unwrap()).unwrap(), schema);
        }
        assert_eq!(by_topic("exo/faults")["schemaName"], "foxglove.Log");
        assert_eq!(Channel::from_id(0), None);
    }

    #[test]
    fn server_info_declares_the_parameters_capability_only() {
        let info: Value = serde_json::from_str(&server_info("lab/exo", "7")).unwrap();
        assert_eq!(info["op"], "serverInfo");
        assert_eq!(info["capabilities"], json!(["parameters"]));
        assert_eq!(info["metadata"]["prefix"], "lab/exo");
        assert_eq!(info["sessionId"], "7");
    }

    #[test]
    fn message_data_is_opcode_subscription_and_time_little_endian_then_the_payload() {
        let f = message_data(0x0403_0201, 0x0c0b_0a09_0807_0605, b"{}");
        assert_eq!(f, [1, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, b'{', b'}']);
    }

    #[test]
    fn client_ops_parse_and_bad_ones_are_named() {
        assert_eq!(
            parse_client(r#"{"op":"subscribe","subscriptions":[{"id":5,"channelId":1}]}"#),
            Ok(ClientOp::Subscribe(vec![Subscription { id: 5, channel_id: 1 }]))
        );
        assert_eq!(
            parse_client(r#"{"op":"unsubscribe","subscriptionIds":[5,6]}"#),
            Ok(ClientOp::Unsubscribe(vec![5, 6]))
        );
        for garbage in ["", "{", "[1]", "42", r#"{"op":7}"#, r#"{"no":"op"}"#] {
            assert!(matches!(parse_client(garbage), Err(ClientError::NotJson(_))), "{garbage:?}");
        }
        assert_eq!(
            parse_client(r#"{"op":"getParameters","parameterNames":[],"id":"a"}"#),
            Ok(ClientOp::GetParameters { names: vec![], id: Some("a".into()) })
        );
        assert_eq!(
            parse_client(r#"{"op":"setParameters","parameters":[{"name":"joint0.pd.kp1","value":1}]}"#),
            Ok(ClientOp::SetParameters { id: None })
        );
        assert_eq!(
            parse_client(r#"{"op":"subscribeParameterUpdates","parameterNames":[]}"#),
            Err(ClientError::UnknownOp("subscribeParameterUpdates".into()))
        );
        for bad in [
            r#"{"op":"subscribe"}"#,
            r#"{"op":"subscribe","subscriptions":[{"id":-1,"channelId":1}]}"#,
            r#"{"op":"subscribe","subscriptions":[{"id":1}]}"#,
            r#"{"op":"unsubscribe","subscriptionIds":"all"}"#,
            r#"{"op":"getParameters","parameterNames":"all"}"#,
            r#"{"op":"setParameters"}"#,
        ] {
            assert!(matches!(parse_client(bad), Err(ClientError::Malformed { .. })), "{bad}");
        }
    }

    #[test]
    fn parameters_are_every_law_s_gains_per_joint_and_the_active_law() {
        let mut g = JointGains::new(1, 0, 1, Controller::Sosmcc);
        g.push(Controller::Pd, GainId::Kp1, 30.0).unwrap();
        g.push(Controller::Sosmcc, GainId::K1, 18.0).unwrap();
        let p = parameters(&[g]);
        let names: Vec<&str> = p.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["joint0.active", "joint0.pd.kp1", "joint0.sosmcc.k1"]);
        let all: Value = serde_json::from_str(&parameter_values(&p, &[], Some("q"))).unwrap();
        assert_eq!(all["op"], "parameterValues");
        assert_eq!(all["id"], "q");
        assert_eq!(all["parameters"][0], json!({"name": "joint0.active", "value": "sosmcc"}));
        assert_eq!(all["parameters"].as_array().unwrap().len(), 3);
        let one: Value =
            serde_json::from_str(&parameter_values(&p, &["joint0.pd.kp1".into(), "nope".into()], None)).unwrap();
        assert_eq!(one["parameters"], json!([{"name": "joint0.pd.kp1", "value": 30.0}]));
        assert!(one.get("id").is_none());
        let refused: Value = serde_json::from_str(&status_for(Level::Error, "read-only", Some("s"))).unwrap();
        assert_eq!((&refused["level"], &refused["id"]), (&json!(2), &json!("s")));
    }
}
