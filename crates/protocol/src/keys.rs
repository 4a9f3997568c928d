//! Key expressions, all under `auv/{vehicle}/`.

/// `auv/{v}/state`
pub fn state(v: &str) -> String {
    format!("auv/{v}/state")
}
/// `auv/{v}/rpm`
pub fn rpm(v: &str) -> String {
    format!("auv/{v}/rpm")
}
/// `auv/{v}/reference`
pub fn reference(v: &str) -> String {
    format!("auv/{v}/reference")
}
/// `auv/{v}/model`
pub fn model(v: &str) -> String {
    format!("auv/{v}/model")
}
/// `auv/{v}/status/{service}`
pub fn status(v: &str, service: &str) -> String {
    format!("auv/{v}/status/{service}")
}
/// Liveliness token `auv/{v}/alive/{service}`
pub fn alive(v: &str, service: &str) -> String {
    format!("auv/{v}/alive/{service}")
}

/// Checks a vehicle id: non-empty, at most 64 characters of `[A-Za-z0-9_-]`
/// (no key-expression wildcards or separators).
pub fn check_vehicle(v: &str) -> Result<(), String> {
    if v.is_empty()
        || v.len() > 64
        || !v
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        return Err(format!(
            "vehicle id {v:?} must be 1 to 64 characters of letters, digits, '_' or '-'"
        ));
    }
    Ok(())
}
