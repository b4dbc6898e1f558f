//! Actions between the flow's [-1, 1] and a task's units, by the runtime's one implementation
//! (`nina_runtime::model::ActionStats`): for a policy's own `action_stats` (`Policy.to_task_units`)
//! and for stats a caller holds without a policy, e.g. a `nina serve` client that read them from the
//! server's metadata (`nina.to_task_units(action_stats, actions)`).

use crate::arrays::{floats, to_numpy};
use crate::errors;
use nina_runtime::model::ActionStats;
use pyo3::prelude::*;

/// Maps `actions` (any shape whose last axis is the stats' action dimension) with `stats`, float32.
pub fn map<'py>(
    py: Python<'py>,
    stats: &ActionStats,
    actions: &Bound<'py, PyAny>,
    to_task: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let x = floats("actions", actions)?;
    let shape = x.shape().to_vec();
    let d = stats.low.len();
    if shape.last() != Some(&d) {
        return Err(errors::input(
            py,
            "actions",
            format!("expected a last axis of {d} (the action dimension), got shape {shape:?}"),
        ));
    }
    let mut v = x.data().to_vec();
    let r = if to_task {
        stats.to_task(&mut v)
    } else {
        stats.to_flow(&mut v)
    };
    r.map_err(|e| errors::to_py(py, e))?;
    Ok(to_numpy(py, v, shape)?.into_any())
}

/// `action_stats` as a model's metadata holds them (`{"low": [D], "high": [D]}`, a dict), checked
/// as the runtime checks a file's: D is the length of `low`.
fn parse(py: Python<'_>, stats: &Bound<'_, PyAny>) -> PyResult<ActionStats> {
    let text: String = py
        .import("json")?
        .call_method1("dumps", (stats,))
        .map_err(|e| errors::input(py, "action_stats", format!("not JSON: {e}")))?
        .extract()?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| errors::input(py, "action_stats", e.to_string()))?;
    let d = v.get("low").and_then(|l| l.as_array()).map_or(0, Vec::len);
    ActionStats::from_json(&v, d).map_err(|e| errors::to_py(py, e))
}

/// Actions from the flow's [-1, 1] to the task's units with `action_stats` (a dict {"low": [D],
/// "high": [D]}, as a model's metadata or a server's `metadata["action_stats"]` holds it): the
/// runtime's one formula, float32, the same bits as `Policy.to_task_units`.
#[pyfunction]
pub fn to_task_units<'py>(
    py: Python<'py>,
    action_stats: &Bound<'py, PyAny>,
    actions: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    map(py, &parse(py, action_stats)?, actions, true)
}

/// The inverse of `to_task_units`: the task's units to the flow's [-1, 1].
#[pyfunction]
pub fn to_flow_units<'py>(
    py: Python<'py>,
    action_stats: &Bound<'py, PyAny>,
    actions: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    map(py, &parse(py, action_stats)?, actions, false)
}
