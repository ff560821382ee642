//! Edits of a task's model parameters, for runs on changed dynamics (the
//! RaE paper's "changing dynamics" experiment: the prior on one model, the
//! new runs on another). An edit is `FIELD:NAME=VALUE`:
//!
//! - `FIELD`: `body_mass` (a body; its inertia is scaled with its mass, so
//!   the mass keeps its distribution), `geom_friction` (a geom's sliding
//!   friction), `dof_damping` (every degree of freedom of a joint),
//!   `actuator_gear` (an actuator's gear, the force per unit of action);
//! - `NAME`: the element's name in the model, or `*` for every element of
//!   that kind (every body but the world);
//! - `VALUE`: `X` sets the value, `+X` and `-X` add to it, `*X` scales it.
//!
//! Edits apply in order when the environment is built, before the first
//! episode; MuJoCo's derived constants (subtree masses, inverse weights)
//! are then recomputed. A value that would make the model invalid (a mass
//! at or below zero, a negative friction or damping, anything not finite)
//! is refused with the edit named, never handed to MuJoCo.

use crate::physics::{Physics, PhysicsError};
use mujoco_rs::wrappers::mj_model::MjtObjBase as mjtObj;
use std::fmt;
use std::str::FromStr;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EditField {
    BodyMass,
    GeomFriction,
    DofDamping,
    ActuatorGear,
}

impl EditField {
    const ALL: [(EditField, &'static str); 4] = [
        (EditField::BodyMass, "body_mass"),
        (EditField::GeomFriction, "geom_friction"),
        (EditField::DofDamping, "dof_damping"),
        (EditField::ActuatorGear, "actuator_gear"),
    ];

    pub fn name(self) -> &'static str {
        EditField::ALL.iter().find(|f| f.0 == self).map(|f| f.1).unwrap_or_default()
    }

    fn kind(self) -> mjtObj {
        match self {
            EditField::BodyMass => mjtObj::mjOBJ_BODY,
            EditField::GeomFriction => mjtObj::mjOBJ_GEOM,
            EditField::DofDamping => mjtObj::mjOBJ_JOINT,
            EditField::ActuatorGear => mjtObj::mjOBJ_ACTUATOR,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum EditOp {
    Set,
    Add,
    Scale,
}

/// One edit, `FIELD:NAME=VALUE`.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelEdit {
    pub field: EditField,
    /// An element's name, or `*` for all.
    pub name: String,
    pub op: EditOp,
    pub value: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum EditError {
    #[error(
        "model edit {text:?}: {why} (the form is FIELD:NAME=VALUE, FIELD one of body_mass, \
        geom_friction, dof_damping, actuator_gear; VALUE X, +X, -X or *X)"
    )]
    Syntax { text: String, why: String },
    #[error("model edit {edit}: {source}")]
    Name {
        edit: String,
        #[source]
        source: PhysicsError,
    },
    #[error(
        "model edit {edit}: {what} would become {value}, which MuJoCo cannot simulate ({rule})"
    )]
    Invalid { edit: String, what: String, value: f64, rule: &'static str },
}

impl FromStr for ModelEdit {
    type Err = EditError;

    fn from_str(text: &str) -> Result<ModelEdit, EditError> {
        let bad = |why: &str| EditError::Syntax { text: text.to_string(), why: why.to_string() };
        let (lhs, rhs) = text.split_once('=').ok_or_else(|| bad("no `=`"))?;
        let (field, name) =
            lhs.split_once(':').ok_or_else(|| bad("no `:` between the field and the name"))?;
        let field = EditField::ALL
            .iter()
            .find(|f| f.1 == field.trim())
            .map(|f| f.0)
            .ok_or_else(|| bad(&format!("unknown field {:?}", field.trim())))?;
        let name = name.trim();
        if name.is_empty() {
            return Err(bad("no element name"));
        }
        let rhs = rhs.trim();
        let (op, number) = match rhs.chars().next() {
            Some('+') => (EditOp::Add, &rhs[1..]),
            Some('-') => (EditOp::Add, rhs),
            Some('*') => (EditOp::Scale, &rhs[1..]),
            _ => (EditOp::Set, rhs),
        };
        let value: f64 =
            number.trim().parse().map_err(|_| bad(&format!("{number:?} is not a number")))?;
        if !value.is_finite() {
            return Err(bad("the value is not finite"));
        }
        Ok(ModelEdit { field, name: name.to_string(), op, value })
    }
}

impl fmt::Display for ModelEdit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let value = match self.op {
            EditOp::Set => format!("{}", self.value),
            EditOp::Add if self.value < 0.0 => format!("{}", self.value),
            EditOp::Add => format!("+{}", self.value),
            EditOp::Scale => format!("*{}", self.value),
        };
        write!(f, "{}:{}={value}", self.field.name(), self.name)
    }
}

impl ModelEdit {
    fn new_value(&self, old: f64) -> f64 {
        match self.op {
            EditOp::Set => self.value,
            EditOp::Add => old + self.value,
            EditOp::Scale => old * self.value,
        }
    }
}

/// Parses edits given as text (command-line values, study entries).
pub fn parse_all<S: AsRef<str>>(texts: &[S]) -> Result<Vec<ModelEdit>, EditError> {
    texts.iter().map(|t| t.as_ref().parse()).collect()
}

/// One value an edit changed: `body_mass:left_foot 1.29 -> 1.79`.
#[derive(Clone, Debug, PartialEq)]
pub struct Changed {
    pub what: String,
    pub before: f64,
    pub after: f64,
}

fn element_name(p: &Physics, kind: mjtObj, id: usize) -> String {
    p.model().id_to_name(kind, id).map(str::to_string).unwrap_or_else(|| format!("#{id}"))
}

/// Applies `edits` in order to the model of `p`, then recomputes MuJoCo's
/// derived constants. Every edit is checked before any value is written,
/// so a refused list leaves the model as it was.
pub fn apply(p: &mut Physics, edits: &[ModelEdit]) -> Result<Vec<Changed>, EditError> {
    if edits.is_empty() {
        return Ok(Vec::new());
    }
    // Plan: (edit index, element id) and the new values, checked.
    let mut writes: Vec<(EditField, usize, f64, f64)> = Vec::new();
    let mut changed = Vec::new();
    for e in edits {
        let kind = e.field.kind();
        let ids: Vec<usize> = if e.name == "*" {
            let n = match e.field {
                EditField::BodyMass => p.model().ffi().nbody as usize,
                EditField::GeomFriction => p.model().ffi().ngeom as usize,
                EditField::DofDamping => p.model().ffi().njnt as usize,
                EditField::ActuatorGear => p.nu(),
            };
            (if e.field == EditField::BodyMass { 1 } else { 0 }..n).collect()
        } else {
            vec![p
                .id(kind, &e.name)
                .map_err(|source| EditError::Name { edit: e.to_string(), source })?]
        };
        for id in ids {
            let dofs: Vec<usize> = match e.field {
                EditField::DofDamping => {
                    let j = p
                        .joint(&element_name(p, kind, id))
                        .map_err(|source| EditError::Name { edit: e.to_string(), source })?;
                    (j.dof..j.dof + j.nv).collect()
                }
                _ => vec![id],
            };
            for at in dofs {
                // A value written by an earlier edit of this list counts.
                let old = writes
                    .iter()
                    .rev()
                    .find(|w| w.0 == e.field && w.1 == at)
                    .map(|w| w.3)
                    .unwrap_or_else(|| read(p, e.field, at));
                let new = e.new_value(old);
                let rule = match e.field {
                    EditField::BodyMass if new <= 0.0 => Some("a mass must be > 0"),
                    EditField::GeomFriction | EditField::DofDamping if new < 0.0 => {
                        Some("it must be >= 0")
                    }
                    _ if !new.is_finite() => Some("it must be finite"),
                    _ => None,
                };
                let what = format!("{}:{}", e.field.name(), element_name(p, kind, id));
                if let Some(rule) = rule {
                    return Err(EditError::Invalid { edit: e.to_string(), what, value: new, rule });
                }
                writes.push((e.field, at, old, new));
                changed.push(Changed { what, before: old, after: new });
            }
        }
    }
    for (field, at, _, new) in writes {
        write(p, field, at, new);
    }
    p.data_mut().set_const();
    Ok(changed)
}

fn read(p: &Physics, field: EditField, at: usize) -> f64 {
    let m = p.model();
    match field {
        EditField::BodyMass => m.body_mass()[at],
        EditField::GeomFriction => m.geom_friction()[at][0],
        EditField::DofDamping => m.dof_damping()[at],
        EditField::ActuatorGear => m.actuator_gear()[at][0],
    }
}

fn write(p: &mut Physics, field: EditField, at: usize, value: f64) {
    let m = p.model_mut();
    match field {
        EditField::BodyMass => {
            let old = m.body_mass()[at];
            m.body_mass_mut()[at] = value;
            for x in &mut m.body_inertia_mut()[at] {
                *x *= value / old;
            }
        }
        EditField::GeomFriction => m.geom_friction_mut()[at][0] = value,
        EditField::DofDamping => m.dof_damping_mut()[at] = value,
        EditField::ActuatorGear => m.actuator_gear_mut()[at][0] = value,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edits_parse_and_print_back() {
        for (text, op, value) in [
            ("body_mass:left_foot=+0.5", EditOp::Add, 0.5),
            ("body_mass:left_foot=-0.25", EditOp::Add, -0.25),
            ("geom_friction:*=*0.5", EditOp::Scale, 0.5),
            ("dof_damping:hinge=2", EditOp::Set, 2.0),
        ] {
            let e: ModelEdit = text.parse().unwrap();
            assert_eq!((e.op, e.value), (op, value), "{text}");
            assert_eq!(e.to_string(), text);
        }
        for bad in [
            "body_mass=1",
            "body_mass:x",
            "mass:x=1",
            "body_mass:=1",
            "body_mass:x=abc",
            "body_mass:x=*nan",
            "body_mass:x=inf",
        ] {
            let e = bad.parse::<ModelEdit>().unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("FIELD:NAME=VALUE"), "{bad}: {e}");
        }
    }
}
