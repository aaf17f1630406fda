//! Records other programs read (`summary.json`, `positions.jsonl`) are versioned contracts: each
//! says its form in a `schema` field, and a reader takes only its own form, naming the field
//! that does not fit by its path, so a renamed key is an error where it is read, never a zero.

use serde::de::DeserializeOwned;

/// `text` as a record of the form `schema`. `without_schema` says what a record with no
/// `schema` field is (one written before the contract was versioned).
pub fn parse<T: DeserializeOwned>(
    text: &str,
    schema: &str,
    without_schema: &str,
) -> anyhow::Result<T> {
    let value: serde_json::Value =
        serde_json::from_str(text).map_err(|e| anyhow::anyhow!("not JSON: {e}"))?;
    match value.get("schema").and_then(|s| s.as_str()) {
        Some(s) if s == schema => {}
        Some(other) => {
            anyhow::bail!("field schema: {other:?} is not {schema:?}, the form this sgloc reads")
        }
        None => anyhow::bail!("field schema: missing; {without_schema}"),
    }
    serde_path_to_error::deserialize(value)
        .map_err(|e| anyhow::anyhow!("field {}: {}", e.path(), e.inner()))
}
