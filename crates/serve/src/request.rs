//! The `/act` body: parsed and checked against the policy's observation schema before anything
//! reaches the planner, so a bad request is refused with the field it got wrong and never
//! disturbs the batch it would have joined.

use msfm_train::ObservationKey;
use serde_json::{Map, Value};

/// What a request must look like for one policy.
#[derive(Clone, Debug)]
pub struct Schema {
    /// The observation's keys and widths, in order.
    pub keys: Vec<ObservationKey>,
    /// Whether a previous observation is read too (Square).
    pub uses_previous: bool,
    /// The most observations one request may carry.
    pub max_batch: usize,
}

/// One plan to make.
#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    /// The observation's keys concatenated in schema order.
    pub current: Vec<f64>,
    /// The previous observation, the same way (`None`: the first step).
    pub previous: Option<Vec<f64>>,
    /// The seed of the plan's sources (`None`: fresh draws).
    pub seed: Option<u64>,
}

/// A checked `/act` request.
#[derive(Clone, Debug, PartialEq)]
pub struct ActRequest {
    /// The plans asked for.
    pub rows: Vec<Row>,
    /// Whether it came as `observations` (a list), so the reply is a list too.
    pub batched: bool,
}

/// A refused request: the HTTP status, the field at fault and why.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct RequestError {
    /// 400, 401, 413.
    pub status: u16,
    /// The JSON path of the field at fault (empty for the body as a whole).
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

impl RequestError {
    /// A 400 for `field`.
    pub fn bad(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self { status: 400, field: field.into(), message: message.into() }
    }
}

/// The declared range of every observation value, `[−OBSERVATION_LIMIT, OBSERVATION_LIMIT]`
/// (`GET /info`'s `observation_limit`): far beyond any pose in pixels, metres or radians, and
/// far below where a plan's arithmetic would lose its meaning.
pub const OBSERVATION_LIMIT: f64 = 1e6;

const SINGLE: [&str; 3] = ["observation", "previous_observation", "seed"];
const BATCH: [&str; 3] = ["observations", "previous_observations", "seeds"];

/// Parses and checks an `/act` body against `schema`.
pub fn parse(body: &[u8], schema: &Schema) -> Result<ActRequest, RequestError> {
    let value: Value = serde_json::from_slice(body)
        .map_err(|e| RequestError::bad("", format!("malformed JSON: {e}")))?;
    let Value::Object(top) = value else {
        return Err(RequestError::bad("", "the body must be a JSON object"));
    };
    if let Some(key) =
        top.keys().find(|k| !SINGLE.contains(&k.as_str()) && !BATCH.contains(&k.as_str()))
    {
        return Err(RequestError::bad(
            key.as_str(),
            "unknown field (expected observation, previous_observation, seed, or their plurals)",
        ));
    }
    let single = SINGLE.iter().any(|k| top.contains_key(*k));
    let batch = BATCH.iter().any(|k| top.contains_key(*k));
    match (single, batch) {
        (true, true) => Err(RequestError::bad(
            "observations",
            "give either observation (one plan) or observations (a list), not both",
        )),
        (false, false) => Err(RequestError::bad("observation", "missing")),
        (true, false) => {
            let observation = top
                .get("observation")
                .ok_or_else(|| RequestError::bad("observation", "missing"))?;
            let row = Row {
                current: observation_values(observation, "observation", schema)?,
                previous: previous(
                    top.get("previous_observation"),
                    "previous_observation",
                    schema,
                )?,
                seed: seed(top.get("seed"), "seed")?,
            };
            Ok(ActRequest { rows: vec![row], batched: false })
        }
        (false, true) => parse_batch(&top, schema),
    }
}

fn parse_batch(top: &Map<String, Value>, schema: &Schema) -> Result<ActRequest, RequestError> {
    let observations = top
        .get("observations")
        .ok_or_else(|| RequestError::bad("observations", "missing"))?
        .as_array()
        .ok_or_else(|| RequestError::bad("observations", "must be a list of observations"))?;
    if observations.is_empty() {
        return Err(RequestError::bad("observations", "empty: nothing to plan"));
    }
    if observations.len() > schema.max_batch {
        return Err(RequestError {
            status: 413,
            field: "observations".into(),
            message: format!(
                "{} observations; this server plans at most {} per request",
                observations.len(),
                schema.max_batch
            ),
        });
    }
    let list = |name: &str| -> Result<Option<&Vec<Value>>, RequestError> {
        match top.get(name) {
            None => Ok(None),
            Some(Value::Array(items)) if items.len() == observations.len() => Ok(Some(items)),
            Some(Value::Array(items)) => Err(RequestError::bad(
                name,
                format!("{} entries for {} observations", items.len(), observations.len()),
            )),
            Some(_) => Err(RequestError::bad(name, "must be a list, one entry per observation")),
        }
    };
    let (previous_list, seeds) = (list("previous_observations")?, list("seeds")?);
    let mut rows = Vec::with_capacity(observations.len());
    for (i, observation) in observations.iter().enumerate() {
        let field = |name: &str| format!("{name}[{i}]");
        rows.push(Row {
            current: observation_values(observation, &field("observations"), schema)?,
            previous: previous(
                previous_list.map(|l| &l[i]),
                &field("previous_observations"),
                schema,
            )?,
            seed: seed(seeds.map(|l| &l[i]), &field("seeds"))?,
        });
    }
    Ok(ActRequest { rows, batched: true })
}

/// A previous observation: absent or `null` is the first step.
fn previous(
    value: Option<&Value>,
    field: &str,
    schema: &Schema,
) -> Result<Option<Vec<f64>>, RequestError> {
    match value {
        None | Some(Value::Null) => Ok(None),
        Some(_) if !schema.uses_previous => {
            Err(RequestError::bad(field, "this policy reads only the current observation"))
        }
        Some(v) => observation_values(v, field, schema).map(Some),
    }
}

fn seed(value: Option<&Value>, field: &str) -> Result<Option<u64>, RequestError> {
    match value {
        None | Some(Value::Null) => Ok(None),
        Some(v) => v
            .as_u64()
            .map(Some)
            .ok_or_else(|| RequestError::bad(field, format!("{v} is not an integer in [0, 2^64)"))),
    }
}

/// The observation's values in schema order; every key present with its width, finite, and
/// nothing else.
fn observation_values(
    value: &Value,
    field: &str,
    schema: &Schema,
) -> Result<Vec<f64>, RequestError> {
    let Value::Object(keys) = value else {
        return Err(RequestError::bad(
            field,
            "must be an object of named arrays (see GET /info for the keys)",
        ));
    };
    if let Some(unknown) = keys.keys().find(|k| !schema.keys.iter().any(|s| &s.key == *k)) {
        let expected: Vec<&str> = schema.keys.iter().map(|s| s.key.as_str()).collect();
        return Err(RequestError::bad(
            format!("{field}.{unknown}"),
            format!("unknown key (this policy reads {expected:?})"),
        ));
    }
    let mut values = Vec::with_capacity(schema.keys.iter().map(|k| k.width).sum());
    for ObservationKey { key, width } in &schema.keys {
        let path = format!("{field}.{key}");
        let entry = keys
            .get(key)
            .ok_or_else(|| RequestError::bad(&path, format!("missing ({width} numbers)")))?;
        let items = entry.as_array().ok_or_else(|| {
            RequestError::bad(&path, format!("must be a list of {width} numbers"))
        })?;
        if items.len() != *width {
            return Err(RequestError::bad(
                &path,
                format!("{} values; expected {width}", items.len()),
            ));
        }
        for (k, item) in items.iter().enumerate() {
            match item.as_f64() {
                Some(v) if v.abs() <= OBSERVATION_LIMIT => values.push(v),
                Some(v) if v.is_finite() => {
                    return Err(RequestError::bad(
                        format!("{path}[{k}]"),
                        format!(
                            "{item} is outside the declared range [-{OBSERVATION_LIMIT:e}, {OBSERVATION_LIMIT:e}] (GET /info: observation_limit)"
                        ),
                    ));
                }
                _ => {
                    return Err(RequestError::bad(
                        format!("{path}[{k}]"),
                        format!("{item} is not a finite number"),
                    ));
                }
            }
        }
    }
    Ok(values)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pusht() -> Schema {
        Schema {
            keys: vec![ObservationKey { key: "state".into(), width: 5 }],
            uses_previous: false,
            max_batch: 4,
        }
    }

    fn square() -> Schema {
        let keys =
            [("a", 2), ("b", 1)].map(|(k, w)| ObservationKey { key: k.into(), width: w }).to_vec();
        Schema { keys, uses_previous: true, max_batch: 4 }
    }

    fn refused(body: &str, schema: &Schema) -> RequestError {
        parse(body.as_bytes(), schema).expect_err(body)
    }

    #[test]
    fn single_and_batched_requests_parse_in_schema_order() {
        let one = parse(br#"{"observation": {"state": [1, 2, 3, 4, 0.5]}, "seed": 7}"#, &pusht())
            .unwrap();
        assert_eq!(
            one,
            ActRequest {
                rows: vec![Row {
                    current: vec![1.0, 2.0, 3.0, 4.0, 0.5],
                    previous: None,
                    seed: Some(7)
                }],
                batched: false
            }
        );
        let body = br#"{"observations": [{"b": [3], "a": [1, 2]}, {"a": [4, 5], "b": [6]}],
                        "previous_observations": [null, {"a": [0, 0], "b": [1]}], "seeds": [1, null]}"#;
        let batch = parse(body, &square()).unwrap();
        assert!(batch.batched);
        assert_eq!(
            batch.rows[0],
            Row { current: vec![1.0, 2.0, 3.0], previous: None, seed: Some(1) }
        );
        assert_eq!(
            batch.rows[1],
            Row { current: vec![4.0, 5.0, 6.0], previous: Some(vec![0.0, 0.0, 1.0]), seed: None }
        );
    }

    #[test]
    fn bad_requests_name_the_field() {
        let cases: [(&str, Schema, u16, &str); 15] = [
            ("{not json", pusht(), 400, ""),
            ("[1, 2]", pusht(), 400, ""),
            ("{}", pusht(), 400, "observation"),
            (r#"{"observation": {"state": [1, 2, 3, 4]}}"#, pusht(), 400, "observation.state"),
            (
                r#"{"observation": {"state": [1, 2, 3, 4, "x"]}}"#,
                pusht(),
                400,
                "observation.state[4]",
            ),
            (r#"{"observation": {"state": [1, 2, 3, 4, 1e999]}}"#, pusht(), 400, ""),
            (
                r#"{"observation": {"state": [1e32, 1, 2, 3, 4]}}"#,
                pusht(),
                400,
                "observation.state[0]",
            ),
            (
                r#"{"observation": {"state": [1, 2, -1000001, 3, 4]}}"#,
                pusht(),
                400,
                "observation.state[2]",
            ),
            (r#"{"observation": {"stat": [1, 2, 3, 4, 5]}}"#, pusht(), 400, "observation.stat"),
            (r#"{"observation": {"state": [1, 2, 3, 4, 5]}, "seed": -1}"#, pusht(), 400, "seed"),
            (r#"{"observation": {"state": [1, 2, 3, 4, 5]}, "extra": 1}"#, pusht(), 400, "extra"),
            (
                r#"{"observation": {"state": [1, 2, 3, 4, 5]}, "previous_observation": {"state": [1, 2, 3, 4, 5]}}"#,
                pusht(),
                400,
                "previous_observation",
            ),
            (
                r#"{"observations": [{"a": [1, 2], "b": [3]}], "seeds": [1, 2]}"#,
                square(),
                400,
                "seeds",
            ),
            (
                r#"{"observations": [{"a": [1, 2], "b": [3]}, {"a": [1], "b": [3]}]}"#,
                square(),
                400,
                "observations[1].a",
            ),
            (
                r#"{"observations": [{"b": [1]}, {"b": [1]}, {"b": [1]}, {"b": [1]}, {"b": [1]}]}"#,
                square(),
                413,
                "observations",
            ),
        ];
        for (body, schema, status, field) in cases {
            let err = refused(body, &schema);
            assert_eq!((err.status, err.field.as_str()), (status, field), "{body}: {err}");
        }
    }

    /// Seeded mutations of good bodies (huge, tiny and subnormal finite numbers, wrong types,
    /// missing and extra keys, cut text): every body parses to rows within the declared range
    /// or is refused with a 4xx; none panics.
    #[test]
    fn mutated_bodies_never_panic_and_every_accepted_value_is_in_range() {
        use rand::{RngExt, SeedableRng};
        type Rng = rand_chacha::ChaCha8Rng;
        let mut rng = Rng::seed_from_u64(38);
        let numbers = [
            "1e32",
            "-1e200",
            "1.7976931348623157e308",
            "5e-324",
            "1e-300",
            "0",
            "-0.0",
            "999999",
            "1000001",
            "1e999",
            "\"1\"",
            "null",
        ];
        let schemas = [pusht(), square()];
        let (mut accepted, mut refused) = (0, 0);
        for _ in 0..3000 {
            let schema = &schemas[rng.random_range(0..2)];
            let mut value = |rng: &mut Rng| {
                if rng.random_bool(0.3) {
                    numbers[rng.random_range(0..numbers.len())].to_string()
                } else {
                    format!("{}", rng.random_range(-600.0..600.0))
                }
            };
            let observation = |rng: &mut Rng, value: &mut dyn FnMut(&mut Rng) -> String| {
                let mut keys = Vec::new();
                for k in schema.keys.iter().filter(|_| rng.random_bool(0.95)).collect::<Vec<_>>() {
                    let width =
                        if rng.random_bool(0.95) { k.width } else { rng.random_range(0..8) };
                    let values: Vec<String> = (0..width).map(|_| value(rng)).collect();
                    keys.push(format!("\"{}\": [{}]", k.key, values.join(", ")));
                }
                format!("{{{}}}", keys.join(", "))
            };
            let mut body = if rng.random_bool(0.5) {
                format!(
                    "{{\"observation\": {}, \"seed\": {}}}",
                    observation(&mut rng, &mut value),
                    rng.random_range(0..5u8)
                )
            } else {
                let count = rng.random_range(0..6);
                let list: Vec<String> =
                    (0..count).map(|_| observation(&mut rng, &mut value)).collect();
                format!("{{\"observations\": [{}]}}", list.join(", "))
            };
            if rng.random_bool(0.05) {
                body.truncate(rng.random_range(0..body.len()));
            }
            match parse(body.as_bytes(), schema) {
                Ok(request) => {
                    accepted += 1;
                    for row in &request.rows {
                        let width: usize = schema.keys.iter().map(|k| k.width).sum();
                        assert_eq!(row.current.len(), width, "{body}");
                        assert!(row.current.iter().all(|v| v.abs() <= OBSERVATION_LIMIT), "{body}");
                    }
                }
                Err(e) => {
                    refused += 1;
                    assert!(e.status == 400 || e.status == 413, "{body}: {e}");
                }
            }
        }
        assert!(accepted > 300 && refused > 300, "{accepted} accepted, {refused} refused");
    }
}
