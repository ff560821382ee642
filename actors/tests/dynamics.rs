//! Changed dynamics (`--model-set`): edits reach the model and MuJoCo's
//! derived constants, change what the task does under the same actions,
//! and bad edits are refused with the edit named, the model untouched.

use raed_actors::dynamics::{parse_all, EditError};
use raed_actors::{Env, EnvConfig, EnvError};

fn walker(edits: &[&str]) -> Result<Env, EnvError> {
    let mut c = EnvConfig::new("walker.walk", 5);
    c.model_edits = parse_all(edits)?;
    Env::new(&c)
}

/// The observations of 60 steps of a fixed action sequence.
fn rollout(env: &mut Env) -> Vec<f64> {
    env.reset().unwrap();
    let n = env.action_spec().len();
    let mut out = Vec::new();
    for t in 0..60 {
        let a: Vec<f64> = (0..n).map(|i| ((t * 7 + i * 3) % 11) as f64 / 5.0 - 1.0).collect();
        env.step(&a).unwrap();
        let o = env.observation();
        for i in 0..o.len() {
            out.extend_from_slice(o.values(i));
        }
    }
    out
}

#[test]
fn an_edited_mass_reaches_the_model_and_changes_the_motion() {
    let mut plain = walker(&[]).unwrap();
    let mut heavy = walker(&["body_mass:left_foot=+0.5", "body_mass:right_foot=*2"]).unwrap();
    let (p, h) = (plain.physics(), heavy.physics());
    let (lf, rf, torso) =
        (p.body("left_foot").unwrap(), p.body("right_foot").unwrap(), p.body("torso").unwrap());
    let (mp, mh) = (p.model().body_mass(), h.model().body_mass());
    assert!((mh[lf] - mp[lf] - 0.5).abs() < 1e-12 && (mh[rf] - 2.0 * mp[rf]).abs() < 1e-12);
    // The inertia follows the mass; MuJoCo's derived subtree mass is
    // recomputed (the torso's subtree holds both legs).
    let scale = mh[lf] / mp[lf];
    for k in 0..3 {
        assert!(
            (h.model().body_inertia()[lf][k] - scale * p.model().body_inertia()[lf][k]).abs()
                < 1e-12
        );
    }
    let added = 0.5 + mp[rf];
    assert!(
        (h.model().body_subtreemass()[torso] - p.model().body_subtreemass()[torso] - added).abs()
            < 1e-9
    );
    assert_eq!(heavy.model_changes().len(), 2);
    assert_eq!(heavy.model_changes()[0].what, "body_mass:left_foot");

    // Same seed, same actions: the unedited model repeats itself, the
    // edited one moves differently.
    let a = rollout(&mut plain);
    assert_eq!(a, rollout(&mut walker(&[]).unwrap()), "deterministic");
    let b = rollout(&mut heavy);
    let diff = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    assert!(diff > 1e-3, "heavier feet changed nothing (max difference {diff})");
}

#[test]
fn every_element_and_the_other_fields() {
    let p = walker(&[]).unwrap();
    let e =
        walker(&["geom_friction:*=*0.5", "dof_damping:left_hip=+1", "actuator_gear:left_hip=*0.5"])
            .unwrap();
    let (fp, fe) = (p.physics().model().geom_friction(), e.physics().model().geom_friction());
    assert!(
        fp.len() > 3
            && fp.iter().zip(fe).all(|(a, b)| (b[0] - 0.5 * a[0]).abs() < 1e-12 && a[1] == b[1])
    );
    let dof = p.physics().joint("left_hip").unwrap().dof;
    assert!(
        (e.physics().model().dof_damping()[dof] - p.physics().model().dof_damping()[dof] - 1.0)
            .abs()
            < 1e-12
    );
    let act = e
        .physics()
        .model()
        .name_to_id(mujoco_rs::wrappers::mj_model::MjtObjBase::mjOBJ_ACTUATOR, "left_hip")
        .unwrap();
    assert!(
        (e.physics().model().actuator_gear()[act][0]
            - 0.5 * p.physics().model().actuator_gear()[act][0])
            .abs()
            < 1e-12
    );
}

#[test]
fn bad_edits_are_refused_with_the_edit_named() {
    for (edit, says) in [
        ("body_mass:left_foot=-100", "a mass must be > 0"),
        ("body_mass:left_foot=*0", "a mass must be > 0"),
        ("geom_friction:*=-1", "must be >= 0"),
        ("body_mass:no_such_body=1", "no_such_body"),
        ("dof_damping:torso=1", "torso"),
    ] {
        let e = walker(&[edit]).err().unwrap_or_else(|| panic!("{edit} was taken"));
        let text = e.to_string();
        assert!(
            matches!(e, EnvError::Edit(EditError::Invalid { .. } | EditError::Name { .. })),
            "{edit}: {e:?}"
        );
        assert!(text.contains(edit) && text.contains(says), "{edit}: {text}");
    }
}
