//! A MuJoCo simulation as the Control Suite drives it: the same step
//! sequence as `dm_control.mujoco.Physics` (legacy step: `mj_step2`, more
//! `mj_step`s, then `mj_step1`, so that positions and velocities are current
//! when the task observes), the same reset context (reset, forward with
//! actuation disabled, the task's initialisation, forward again), and named
//! access to joints, bodies, sites and sensors.

use mujoco_rs::mujoco_c::{mjtDisableBit, mjtIntegrator};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtObjBase as mjtObj;
use std::path::{Path, PathBuf};

/// MuJoCo's warning counters, in `mjtWarning` order.
const WARNING_NAMES: [&str; 9] = [
    "inertia",
    "contact full",
    "constraint full",
    "vgeom full",
    "bad qpos",
    "bad qvel",
    "bad qacc",
    "bad ctrl",
    "nan",
];

#[derive(Debug, thiserror::Error)]
pub enum PhysicsError {
    #[error("cannot load model {path}: {reason}")]
    Load { path: String, reason: String },
    #[error("model {model} has no {kind} named {name:?}")]
    NoSuchName { model: String, kind: &'static str, name: String },
    #[error("the simulation became invalid ({0}); the episode must be reset")]
    Diverged(String),
    #[error(
        "the Control Suite models are not installed at {0} (run scripts/setup.sh, or set \
        RAED_SUITE_DIR)"
    )]
    NoSuite(PathBuf),
    #[error("{0}")]
    Other(String),
}

/// The directory holding the Control Suite's XML models: `$RAED_SUITE_DIR`
/// at run time, else the one the build was configured with
/// (`.deps/models/...`, filled by scripts/setup.sh).
pub fn suite_dir() -> Result<PathBuf, PhysicsError> {
    let dir = std::env::var_os("RAED_SUITE_DIR")
        .map(PathBuf::from)
        .or_else(|| option_env!("RAED_SUITE_DIR").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(".deps/models/py/dm_control/suite"));
    if dir.join("cartpole.xml").is_file() {
        Ok(dir)
    } else {
        Err(PhysicsError::NoSuite(dir))
    }
}

/// Sends MuJoCo's warnings and errors to stderr, each distinct message once per
/// process (by default MuJoCo appends warnings to `MUJOCO_LOG.TXT` in the
/// working directory). Installed before the first model loads.
fn route_mujoco_log() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    fn handler(m: &MjLogMessage) {
        if matches!(m.level(), MjtLogLevel::mjLOG_DEBUG | MjtLogLevel::mjLOG_INFO) {
            return;
        }
        static SEEN: std::sync::Mutex<std::collections::BTreeSet<String>> =
            std::sync::Mutex::new(std::collections::BTreeSet::new());
        let subject = m.subject().to_string();
        // The suite's own models use attributes MuJoCo 3.17 calls
        // deprecated (cheetah's `settotalmass`); that is not news to a user.
        if subject.contains("is deprecated") && std::env::var_os("RAED_MUJOCO_VERBOSE").is_none() {
            return;
        }
        if SEEN.lock().map(|mut s| s.insert(subject.clone())).unwrap_or(true) {
            eprintln!("mujoco {:?}: {subject}", m.level());
        }
    }
    // SAFETY: it only swaps MuJoCo's global log callback; it runs once,
    // before this process loads its first model.
    ONCE.call_once(|| unsafe { set_log_handler(handler) });
}

/// A joint's addresses in `qpos` and `qvel`.
#[derive(Clone, Copy, Debug)]
pub struct Joint {
    pub id: usize,
    pub qpos: usize,
    pub nq: usize,
    pub dof: usize,
    pub nv: usize,
}

pub struct Physics {
    data: MjData<Box<MjModel>>,
    name: String,
    warnings: [i32; 9],
}

fn obj_kind(kind: mjtObj) -> &'static str {
    match kind {
        mjtObj::mjOBJ_BODY => "body",
        mjtObj::mjOBJ_JOINT => "joint",
        mjtObj::mjOBJ_GEOM => "geom",
        mjtObj::mjOBJ_SITE => "site",
        mjtObj::mjOBJ_SENSOR => "sensor",
        mjtObj::mjOBJ_CAMERA => "camera",
        mjtObj::mjOBJ_ACTUATOR => "actuator",
        mjtObj::mjOBJ_MATERIAL => "material",
        _ => "object",
    }
}

impl Physics {
    /// Loads an MJCF file (its includes resolve relative to it).
    pub fn from_xml(path: &Path) -> Result<Physics, PhysicsError> {
        route_mujoco_log();
        let model = MjModel::from_xml(path).map_err(|e| PhysicsError::Load {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        Ok(Physics::from_model(model, name))
    }

    /// Loads MJCF text whose relative includes resolve against `dir`: the
    /// text is written to a private temporary file beside nothing else and
    /// includes are made absolute, so the installed package stays untouched.
    pub fn from_xml_text(text: &str, dir: &Path, name: &str) -> Result<Physics, PhysicsError> {
        route_mujoco_log();
        let dir_s = dir.to_string_lossy();
        let text = text.replace("file=\"./", &format!("file=\"{dir_s}/"));
        let tmp = std::env::temp_dir().join(format!(
            "raed-{}-{}-{}.xml",
            name,
            std::process::id(),
            unique()
        ));
        std::fs::write(&tmp, text.as_bytes()).map_err(|e| PhysicsError::Load {
            path: tmp.display().to_string(),
            reason: e.to_string(),
        })?;
        let model = MjModel::from_xml(&tmp);
        let _ = std::fs::remove_file(&tmp);
        let model = model
            .map_err(|e| PhysicsError::Load { path: name.to_string(), reason: e.to_string() })?;
        Ok(Physics::from_model(model, name.to_string()))
    }

    fn from_model(model: MjModel, name: String) -> Physics {
        let data = MjData::new(Box::new(model));
        Physics { data, name, warnings: [0; 9] }
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// Mutable model access, for tasks that randomise model fields at reset
    /// (positions and sizes of targets), which MuJoCo allows between steps.
    pub fn model_mut(&mut self) -> &mut MjModel {
        // SAFETY: only numeric model fields that MuJoCo documents as safe to
        // change between steps are written (geom/body poses and sizes); the
        // layout is never touched.
        unsafe { self.data.model_mut() }
    }

    pub fn data(&self) -> &MjData<Box<MjModel>> {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut MjData<Box<MjModel>> {
        &mut self.data
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn id(&self, kind: mjtObj, name: &str) -> Result<usize, PhysicsError> {
        self.model().name_to_id(kind, name).ok_or_else(|| PhysicsError::NoSuchName {
            model: self.name.clone(),
            kind: obj_kind(kind),
            name: name.to_string(),
        })
    }

    pub fn body(&self, name: &str) -> Result<usize, PhysicsError> {
        self.id(mjtObj::mjOBJ_BODY, name)
    }
    pub fn site(&self, name: &str) -> Result<usize, PhysicsError> {
        self.id(mjtObj::mjOBJ_SITE, name)
    }
    pub fn geom(&self, name: &str) -> Result<usize, PhysicsError> {
        self.id(mjtObj::mjOBJ_GEOM, name)
    }
    pub fn camera(&self, name: &str) -> Result<usize, PhysicsError> {
        self.id(mjtObj::mjOBJ_CAMERA, name)
    }

    pub fn joint(&self, name: &str) -> Result<Joint, PhysicsError> {
        let id = self.id(mjtObj::mjOBJ_JOINT, name)?;
        let m = self.model().ffi();
        // SAFETY: id < njnt (name_to_id), arrays have njnt entries.
        let (qpos, dof, ty) = unsafe {
            (*m.jnt_qposadr.add(id) as usize, *m.jnt_dofadr.add(id) as usize, *m.jnt_type.add(id))
        };
        let (nq, nv) = match ty {
            0 => (7, 6), // free
            1 => (4, 3), // ball
            _ => (1, 1), // slide, hinge
        };
        Ok(Joint { id, qpos, nq, dof, nv })
    }

    /// `(address, dimension)` of a sensor in `sensordata`.
    pub fn sensor(&self, name: &str) -> Result<(usize, usize), PhysicsError> {
        let id = self.id(mjtObj::mjOBJ_SENSOR, name)?;
        let m = self.model().ffi();
        // SAFETY: id < nsensor.
        unsafe { Ok((*m.sensor_adr.add(id) as usize, *m.sensor_dim.add(id) as usize)) }
    }

    pub fn nq(&self) -> usize {
        self.model().ffi().nq as usize
    }
    pub fn nv(&self) -> usize {
        self.model().ffi().nv as usize
    }
    pub fn nu(&self) -> usize {
        self.model().ffi().nu as usize
    }
    pub fn timestep(&self) -> f64 {
        self.model().opt().timestep
    }
    pub fn time(&self) -> f64 {
        self.data.time()
    }
    pub fn set_time(&mut self, t: f64) {
        self.data.set_time(t);
    }
    pub fn ncon(&self) -> usize {
        self.data.ffi().ncon.max(0) as usize
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }
    pub fn qpos_mut(&mut self) -> &mut [f64] {
        self.data.qpos_mut()
    }
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }
    pub fn qvel_mut(&mut self) -> &mut [f64] {
        self.data.qvel_mut()
    }
    pub fn ctrl(&self) -> &[f64] {
        self.data.ctrl()
    }
    pub fn act(&self) -> &[f64] {
        self.data.act()
    }
    pub fn sensordata(&self) -> &[f64] {
        self.data.sensordata()
    }
    pub fn xpos(&self, body: usize) -> [f64; 3] {
        self.data.xpos()[body]
    }
    pub fn xquat(&self, body: usize) -> [f64; 4] {
        self.data.xquat()[body]
    }
    /// Row-major 3×3: `[xx, xy, xz, yx, yy, yz, zx, zy, zz]`.
    pub fn xmat(&self, body: usize) -> [f64; 9] {
        self.data.xmat()[body]
    }
    pub fn site_xpos(&self, site: usize) -> [f64; 3] {
        self.data.site_xpos()[site]
    }
    pub fn site_xmat(&self, site: usize) -> [f64; 9] {
        self.data.site_xmat()[site]
    }
    pub fn geom_xpos(&self, geom: usize) -> [f64; 3] {
        self.data.geom_xpos()[geom]
    }
    pub fn geom_xmat(&self, geom: usize) -> [f64; 9] {
        self.data.geom_xmat()[geom]
    }

    /// Sets the actuators' controls (MuJoCo clamps them to `ctrlrange`).
    pub fn set_control(&mut self, action: &[f64]) {
        let ctrl = self.data.ctrl_mut();
        let n = ctrl.len().min(action.len());
        ctrl[..n].copy_from_slice(&action[..n]);
    }

    fn with_actuation_disabled(&mut self, f: impl FnOnce(&mut Self)) {
        let bit = mjtDisableBit::mjDSBL_ACTUATION as i32;
        let old = self.data.model_opt().disableflags;
        self.data.model_opt_mut().disableflags = old | bit;
        f(self);
        self.data.model_opt_mut().disableflags = old;
    }

    /// `mj_forward`, with actuation disabled as dm_control does after reset.
    pub fn after_reset(&mut self) {
        self.with_actuation_disabled(|p| p.data.forward());
    }

    pub fn forward(&mut self) {
        self.data.forward();
    }

    /// `mj_resetData` and a forward pass without actuation (dm_control's
    /// `Physics.reset`). Clears the warning counters.
    pub fn reset(&mut self) {
        self.data.reset();
        self.after_reset();
        self.warnings = self.warning_counts();
    }

    /// Advances `nstep` physics steps with dm_control's legacy sequence and
    /// fails if MuJoCo raised a new warning (a divergent simulation).
    pub fn step(&mut self, nstep: usize) -> Result<(), PhysicsError> {
        let rk4 = self.model().opt().integrator == mjtIntegrator::mjINT_RK4 as i32;
        if !rk4 {
            self.data.step2();
            for _ in 1..nstep {
                self.data.step();
            }
        } else {
            for _ in 0..nstep {
                self.data.step();
            }
        }
        self.data.step1();
        self.check_warnings()
    }

    fn warning_counts(&self) -> [i32; 9] {
        let mut out = [0; 9];
        for (o, w) in out.iter_mut().zip(self.data.ffi().warning.iter()) {
            *o = w.number;
        }
        out
    }

    /// Fails if a warning counter grew since the last check.
    pub fn check_warnings(&mut self) -> Result<(), PhysicsError> {
        let now = self.warning_counts();
        let new: Vec<&str> =
            (0..9).filter(|&i| now[i] > self.warnings[i]).map(|i| WARNING_NAMES[i]).collect();
        self.warnings = now;
        if new.is_empty() {
            Ok(())
        } else {
            Err(PhysicsError::Diverged(new.join(", ")))
        }
    }

    /// The full integration state (`mjSTATE_INTEGRATION`: time, positions,
    /// velocities, activations, warm start, controls, applied forces, mocap).
    pub fn integration_state(&self) -> Vec<f64> {
        let spec = mujoco_rs::mujoco_c::mjtState::mjSTATE_INTEGRATION as u32;
        let n = self.model().state_size(spec);
        let mut out = vec![0.0; n];
        self.data.read_state_into(spec, &mut out);
        out
    }

    pub fn set_integration_state(&mut self, state: &[f64]) -> Result<(), PhysicsError> {
        let spec = mujoco_rs::mujoco_c::mjtState::mjSTATE_INTEGRATION as u32;
        self.data.set_state(state, spec).map_err(|e| PhysicsError::Other(e.to_string()))
    }
}

fn unique() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}
