//! The affine map between the flow's actions, in [-1, 1], and the task's units: a model file's
//! `nina.action_stats` (`{"low": [D floats], "high": [D floats]}`, docs/formats.md). The one
//! implementation: the Python package (and its LeRobot wrapper) and the MetaWorld client call it.
//! Arithmetic is f32 in a fixed order (scale = (high - low) * 0.5 once; task = low + (a + 1) * scale;
//! flow = (a - low) / scale - 1), so every caller gets the same bits.

use crate::error::{NinaError, Result};

/// A parsed `nina.action_stats`: per action dimension, `task = low + (a + 1) * scale` for a flow action `a`.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionStats {
    /// The task's value of each action dimension at -1.
    pub low: Vec<f32>,
    /// Half the task's range of each dimension ((high - low) / 2).
    pub scale: Vec<f32>,
}

impl ActionStats {
    /// Reads the metadata value for a head of `action_dim` actions: both lists present, `action_dim`
    /// finite numbers each, and `high > low` in every dimension (else the inverse map divides by
    /// zero or flips the sign). Errors name the field.
    pub fn from_json(v: &serde_json::Value, action_dim: usize) -> Result<Self> {
        let list = |key: &str| -> Result<Vec<f32>> {
            let name = format!("action_stats.{key}");
            let a = v.get(key).and_then(|x| x.as_array()).ok_or_else(|| {
                NinaError::input(&name, format!("expected a list of {action_dim} numbers"))
            })?;
            if a.len() != action_dim {
                return Err(NinaError::input(
                    &name,
                    format!(
                        "has {} values, the head has {action_dim} action dimensions",
                        a.len()
                    ),
                ));
            }
            a.iter()
                .map(|x| match x.as_f64() {
                    Some(f) if f.is_finite() && (f as f32).is_finite() => Ok(f as f32),
                    _ => Err(NinaError::input(&name, format!("{x} is not a finite f32"))),
                })
                .collect()
        };
        let (low, high) = (list("low")?, list("high")?);
        if let Some(i) = (0..action_dim).find(|&i| high[i] <= low[i]) {
            return Err(NinaError::input(
                "action_stats",
                format!(
                    "dimension {i}: high {} is not above low {}",
                    high[i], low[i]
                ),
            ));
        }
        let scale = high.iter().zip(&low).map(|(h, l)| (h - l) * 0.5).collect();
        Ok(ActionStats { low, scale })
    }

    fn check(&self, a: &[f32]) -> Result<()> {
        let d = self.low.len();
        if a.len() % d != 0 {
            return Err(NinaError::input(
                "actions",
                format!(
                    "{} values are not a whole number of {d}-dimensional actions",
                    a.len()
                ),
            ));
        }
        if let Some(i) = a.iter().position(|v| !v.is_finite()) {
            return Err(NinaError::input(
                "actions",
                format!("non-finite value {} at index {i}", a[i]),
            ));
        }
        Ok(())
    }

    /// A mapped value past f32 (a huge input) is an error, not an infinity returned as a success.
    fn finite(a: &[f32]) -> Result<()> {
        match a.iter().position(|v| !v.is_finite()) {
            None => Ok(()),
            Some(i) => Err(NinaError::input(
                "actions",
                format!("value at index {i} leaves the f32 range when mapped"),
            )),
        }
    }

    /// Flow actions (in [-1, 1]) to the task's units, in place; the last axis is the action's.
    pub fn to_task(&self, a: &mut [f32]) -> Result<()> {
        self.check(a)?;
        let d = self.low.len();
        for (i, v) in a.iter_mut().enumerate() {
            *v = self.low[i % d] + (*v + 1.0) * self.scale[i % d];
        }
        Self::finite(a)
    }

    /// The task's units to flow actions, in place (the inverse of `to_task`).
    pub fn to_flow(&self, a: &mut [f32]) -> Result<()> {
        self.check(a)?;
        let d = self.low.len();
        for (i, v) in a.iter_mut().enumerate() {
            *v = (*v - self.low[i % d]) / self.scale[i % d] - 1.0;
        }
        Self::finite(a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_both_ways_and_names_bad_stats() {
        let s = ActionStats::from_json(
            &serde_json::json!({"low": [-2.0, 0.0], "high": [2.0, 10.0]}),
            2,
        )
        .unwrap();
        let mut a = vec![-1.0, -1.0, 0.0, 1.0, 1.0, 0.5];
        s.to_task(&mut a).unwrap();
        assert_eq!(a, [-2.0, 0.0, 0.0, 10.0, 2.0, 7.5]);
        s.to_flow(&mut a).unwrap();
        assert_eq!(a, [-1.0, -1.0, 0.0, 1.0, 1.0, 0.5]);
        assert!(s
            .to_task(&mut [0.0; 3])
            .unwrap_err()
            .to_string()
            .contains("3 values"));
        let err = |a: &mut [f32]| s.to_task(a).unwrap_err().to_string();
        assert!(err(&mut [0.0, f32::NAN]).contains("non-finite value NaN at index 1"));
        assert!(err(&mut [3e38, 0.0]).contains("leaves the f32 range"));
        let bad = |v: serde_json::Value| ActionStats::from_json(&v, 2).unwrap_err().to_string();
        assert!(bad(serde_json::json!({"low": [0, 0]})).contains("action_stats.high"));
        assert!(bad(serde_json::json!({"low": [0], "high": [1]})).contains("has 1 values"));
        assert!(bad(serde_json::json!({"low": [0, 1], "high": [1, 1]})).contains("dimension 1"));
        assert!(bad(serde_json::json!({"low": [0, "x"], "high": [1, 2]})).contains("not a finite"));
    }
}
