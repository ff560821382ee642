//! `raed._raed`: the Python face of the client crate. Everything that
//! touches the daemon, shared memory or an archive is the Rust client
//! itself (no second implementation of the wire format); this file only
//! turns its types into Python objects and its errors into exceptions.
//! The Pythonic layer (experiments as keyword arguments, context managers,
//! Gymnasium and dm_env wrappers, torch helpers) is `raed/*.py`.
//!
//! Zero copy: a batch's arrays are numpy arrays over the shared-memory
//! response (read-only, their `base` is the batch object, so the response
//! stays loaned to this process while any of them lives); a step's
//! in-place views are writable numpy arrays over the loaned chunk, made
//! read-only by the writer's next call.
//!
//! iceoryx2's ports here are single-threaded, so every class but `Batch`
//! is `unsendable`: an object belongs to the Python thread that made it
//! (`raed/core.py` checks the thread at each call and raises `RaedError`
//! before pyo3 would panic, and lets go of one whose last reference went
//! on another thread on its own thread, where pyo3 would leak it). A
//! `Batch` may go to any thread; its response is dropped on its stream's
//! thread (see `Loan`).

use numpy::npyffi::{self, npy_intp, NpyTypes, PY_ARRAY_API};
use numpy::{
    PyArrayDescr, PyArrayDescrMethods, PyReadonlyArray1, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};
use raed_client::archive::{Archive, EpisodeEnd};
use raed_client::ipc::actor::ActorWriter;
use raed_client::ipc::control::{Control, ControlRequest, StreamSpec};
use raed_client::ipc::learner::{BatchStream, ReceivedBatch};
use raed_client::ipc::params::{ParamsPublisher, ParamsReader};
use raed_client::ipc::IpcError;
use raed_client::schema::DType;
use raed_client::schema::Schema;
use std::os::raw::{c_int, c_void};
use std::path::PathBuf;
use std::time::Duration;

create_exception!(
    raed,
    RaedError,
    PyException,
    "Any error of raed; the message carries the daemon's or the client's reason."
);
create_exception!(raed, NoDaemonError, RaedError, "No raed daemon answers on the data root.");
create_exception!(
    raed,
    DaemonGoneError,
    RaedError,
    "The daemon this client talked to was killed or crashed."
);
create_exception!(
    raed,
    RefusedError,
    RaedError,
    "The daemon refused the request (unknown \
    experiment, schema mismatch, bad value, ...): the message is its reason."
);
create_exception!(
    raed,
    StreamClosedError,
    RaedError,
    "The batch stream was closed (the experiment closed, or the daemon stopped)."
);
create_exception!(
    raed,
    NoBatchError,
    RaedError,
    "The daemon could not serve this batch (rate limiter, no data yet); the stream stays usable."
);
create_exception!(raed, RaedTimeoutError, RaedError, "A wait for the daemon ran past its timeout.");
create_exception!(
    raed,
    RaedPermissionError,
    RaedError,
    "The data root or its runtime directory belongs to someone else."
);
create_exception!(raed, ArchiveError, RaedError, "An archive could not be opened or read.");

fn err(e: IpcError) -> PyErr {
    let msg = e.to_string();
    match e {
        IpcError::NoDaemon { .. } => NoDaemonError::new_err(msg),
        IpcError::DaemonGone { .. } | IpcError::DaemonNotBack { .. } => {
            DaemonGoneError::new_err(msg)
        }
        IpcError::Refused(_) => RefusedError::new_err(msg),
        IpcError::StreamClosed(_) => StreamClosedError::new_err(msg),
        IpcError::NoBatch { .. } => NoBatchError::new_err(msg),
        IpcError::Timeout { .. } => RaedTimeoutError::new_err(msg),
        IpcError::PermissionDenied { .. } => RaedPermissionError::new_err(msg),
        IpcError::InvalidStep(_) => PyValueError::new_err(msg),
        _ => RaedError::new_err(msg),
    }
}

/// Runs `f` with the GIL released, on this very thread.
///
/// pyo3's `Python::detach` bounds its closure by `Ungil`, because other
/// Python threads run while it does; this function lifts that bound (the
/// client's objects are not `Send`: iceoryx2's ports are single-threaded,
/// and `detach` runs `f` on the calling thread, so capturing them is
/// sound).
///
/// # Safety
///
/// The caller promises what the bound would have: `f` touches no Python
/// object, calls no Python API except after taking the GIL back with
/// `Python::attach` (the stream's interrupt check does), and reads or writes no memory that Python
/// code can reach (numpy buffers, `bytes`, ...), since other Python threads
/// may write it while `f` runs. Data from Python is copied, with the GIL
/// held, before a call; `f` may use only Rust-owned data and the client's
/// own shared memory.
unsafe fn without_gil<T, F: FnOnce() -> T>(py: Python<'_>, f: F) -> T {
    struct SameThread<F>(F);
    // SAFETY: `Python::detach` calls the closure synchronously on the
    // calling thread; nothing crosses to another thread.
    unsafe impl<F> Send for SameThread<F> {}
    struct Out<T>(T);
    // SAFETY: as above, the result is handed back on the same thread.
    unsafe impl<T> Send for Out<T> {}
    let g = SameThread(f);
    let out = py.detach(move || {
        let g = g;
        Out((g.0)())
    });
    out.0
}

fn descr<'py>(py: Python<'py>, d: DType) -> Bound<'py, PyArrayDescr> {
    match d {
        DType::U8 => numpy::dtype::<u8>(py),
        DType::I8 => numpy::dtype::<i8>(py),
        DType::U16 => numpy::dtype::<u16>(py),
        DType::I16 => numpy::dtype::<i16>(py),
        DType::I32 => numpy::dtype::<i32>(py),
        DType::I64 => numpy::dtype::<i64>(py),
        DType::F32 => numpy::dtype::<f32>(py),
        DType::F64 => numpy::dtype::<f64>(py),
    }
}

/// A C-contiguous numpy array over `data` whose `base` is `owner`.
///
/// # Safety
/// `data` must hold `shape.iter().product() * d.size()` bytes aligned for
/// `d`, valid for as long as `owner` lives (and writable if `writable`).
unsafe fn view<'py>(
    py: Python<'py>,
    d: DType,
    shape: &[usize],
    data: *const u8,
    writable: bool,
    owner: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let mut dims: Vec<npy_intp> = shape.iter().map(|&x| x as npy_intp).collect();
    let mut flags = npyffi::NPY_ARRAY_C_CONTIGUOUS | npyffi::NPY_ARRAY_ALIGNED;
    if writable {
        flags |= npyffi::NPY_ARRAY_WRITEABLE;
    }
    // SAFETY: numpy's C API with the GIL held; NewFromDescr steals the
    // descriptor reference, SetBaseObject steals the owner reference (and
    // on failure the array is released).
    unsafe {
        let arr = PY_ARRAY_API.PyArray_NewFromDescr(
            py,
            npyffi::get_type_object(py, NpyTypes::PyArray_Type),
            descr(py, d).into_ptr() as *mut npyffi::PyArray_Descr,
            dims.len() as c_int,
            dims.as_mut_ptr(),
            std::ptr::null_mut(),
            data as *mut c_void,
            flags,
            std::ptr::null_mut(),
        );
        if arr.is_null() {
            return Err(PyErr::fetch(py));
        }
        let arr = Bound::from_owned_ptr(py, arr);
        if PY_ARRAY_API.PyArray_SetBaseObject(
            py,
            arr.as_ptr() as *mut npyffi::PyArrayObject,
            owner.clone().into_ptr(),
        ) < 0
        {
            return Err(PyErr::fetch(py));
        }
        Ok(arr)
    }
}

/// (name, dtype, shape, byte offset) of every array of a stream's batches.
type Arrays = std::sync::Arc<Vec<(String, DType, Vec<usize>, usize)>>;

/// (position, first step, length, terminal, return) of an episode.
type EpisodeRow = (u64, u64, u64, bool, f64);

fn schema_json(s: &Schema) -> String {
    serde_json::to_string(s).expect("a schema serialises")
}

/// Parses schema text (`obs:f32[3],img:u8[8,8,3];action:f32[1]`) into the
/// schema's JSON, with the client's own validation.
#[pyfunction]
fn parse_schema(text: &str) -> PyResult<String> {
    let s = Schema::parse(text).map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(schema_json(&s))
}

/// Parses a selector (`uniform`, `prioritized[:alpha=..,beta=..,beta_final=..,beta_batches=..]`,
/// `fifo`, `lifo`) into its JSON, with the client's own validation.
#[pyfunction]
fn parse_selector(text: &str) -> PyResult<String> {
    let s: raed_client::priority::Selector =
        text.parse().map_err(|e| PyValueError::new_err(format!("selector `{text}`: {e}")))?;
    Ok(serde_json::to_string(&s).expect("a selector serialises"))
}

/// The default data root (`$RAED_ROOT`, `$XDG_DATA_HOME/raed`, ...), as the CLI.
#[pyfunction]
fn default_root() -> PathBuf {
    raed_client::default_root()
}

/// A control connection to the daemon of a data root.
#[pyclass(unsendable, module = "raed._raed")]
struct Client {
    control: Control,
}

#[pymethods]
impl Client {
    #[new]
    fn new(py: Python<'_>, root: PathBuf) -> PyResult<Client> {
        // SAFETY: the closure uses the Rust-owned path alone.
        let control = unsafe { without_gil(py, || Control::connect(&root)) }.map_err(err)?;
        Ok(Client { control })
    }

    /// Sends one control request (JSON of `ControlRequest`); returns the
    /// daemon's answer as JSON, or raises its refusal.
    fn call(&self, py: Python<'_>, request: &str) -> PyResult<String> {
        let req: ControlRequest = serde_json::from_str(request)
            .map_err(|e| PyValueError::new_err(format!("bad request: {e}")))?;
        // SAFETY: the request was parsed from the Python string already.
        let v = unsafe { without_gil(py, || self.control.call(&req)) }.map_err(err)?;
        Ok(v.to_string())
    }

    /// The daemon's status, checked against the typed
    /// `raed_client::status::DaemonStatus` (a key the two sides disagree on
    /// raises), as JSON.
    fn status(&self, py: Python<'_>) -> PyResult<String> {
        // SAFETY: the closure uses the client alone.
        let s = unsafe { without_gil(py, || self.control.status()) }.map_err(err)?;
        serde_json::to_value(&s)
            .map(|v| v.to_string())
            .map_err(|e| RaedError::new_err(format!("the status does not encode: {e}")))
    }

    #[getter]
    fn root(&self) -> PathBuf {
        self.control.root().to_path_buf()
    }
}

/// Publishes steps of one experiment (see `raed.Writer`).
#[pyclass(unsendable, module = "raed._raed")]
struct Writer {
    w: Option<ActorWriter>,
    /// Column strides and dtypes (every column but flags).
    cols: Vec<(String, DType, Vec<usize>, usize)>,
    /// The in-place views handed out for the current step.
    views: Vec<Py<PyAny>>,
}

impl Writer {
    fn live(&mut self) -> PyResult<&mut ActorWriter> {
        self.w.as_mut().ok_or_else(|| RaedError::new_err("the writer is closed"))
    }

    /// The views of the step being written become read-only: the step is
    /// about to be sent (or to move on) and writes through them would land
    /// in a chunk that is no longer this step's.
    fn retire_views(&mut self, py: Python<'_>) -> PyResult<()> {
        for v in self.views.drain(..) {
            v.bind(py).call_method1("setflags", (false,))?;
        }
        Ok(())
    }
}

#[pymethods]
impl Writer {
    #[new]
    fn new(py: Python<'_>, client: &Client, experiment: &str) -> PyResult<Writer> {
        // SAFETY: the closure uses the client and a Rust string alone.
        let w = unsafe { without_gil(py, || ActorWriter::connect(&client.control, experiment)) }
            .map_err(err)?;
        let s = w.schema();
        let cols = s
            .columns()
            .into_iter()
            .filter(|f| f.name != "flags")
            .map(|f| (f.name.clone(), f.dtype, f.shape.clone(), f.stride()))
            .collect();
        Ok(Writer { w: Some(w), cols, views: Vec::new() })
    }

    /// The experiment's schema as JSON.
    fn schema(&mut self) -> PyResult<String> {
        Ok(schema_json(self.live()?.schema()))
    }

    /// Columns a step carries: (name, numpy dtype string, shape), in order.
    fn columns(&self, py: Python<'_>) -> PyResult<Py<PyList>> {
        let l = PyList::empty(py);
        for (n, d, s, _) in &self.cols {
            l.append((n, d.numpy(), s.clone()))?;
        }
        Ok(l.unbind())
    }

    /// Appends one step: one array per column, in `columns()` order, each
    /// C-contiguous with the column's dtype and shape; one copy, into the
    /// shared-memory chunk.
    fn append(&mut self, py: Python<'_>, values: Vec<Bound<'_, PyUntypedArray>>) -> PyResult<()> {
        self.retire_views(py)?;
        if values.len() != self.cols.len() {
            return Err(PyValueError::new_err(format!(
                "{} values given; the schema has {} columns ({})",
                values.len(),
                self.cols.len(),
                self.cols.iter().map(|c| c.0.as_str()).collect::<Vec<_>>().join(", ")
            )));
        }
        let mut parts: Vec<(*const u8, usize)> = Vec::with_capacity(values.len());
        for (v, (name, d, shape, stride)) in values.iter().zip(&self.cols) {
            if !v.dtype().is_equiv_to(&descr(py, *d)) {
                return Err(PyValueError::new_err(format!(
                    "column {name}: dtype {} given, the schema has {}",
                    v.dtype(),
                    d.numpy()
                )));
            }
            if v.shape() != shape.as_slice() && !(v.len() == 1 && shape.is_empty() && v.ndim() <= 1)
            {
                return Err(PyValueError::new_err(format!(
                    "column {name}: shape {:?} given, the schema has {:?}",
                    v.shape(),
                    shape
                )));
            }
            if !v.is_c_contiguous() {
                return Err(PyValueError::new_err(format!(
                    "column {name}: the array is not C-contiguous"
                )));
            }
            // SAFETY: reading the array's data pointer field; `values`
            // keeps the array alive for this call.
            parts.push((unsafe { (*v.as_array_ptr()).fields.data } as *const u8, *stride));
        }
        // Making room for the step may send a full chunk and wait for the
        // daemon (flow control, a rate limiter): without the GIL, so that
        // a learner thread of this process keeps running. The arrays are
        // copied after, with the GIL held, so that no other Python thread
        // writes them during the copy.
        let w = self.live()?;
        // SAFETY: `next_step` touches the writer's own chunk alone, none of
        // the arrays.
        let slots: Vec<(usize, usize)> = unsafe {
            without_gil(py, || -> Result<Vec<(usize, usize)>, IpcError> {
                let mut slot = w.next_step()?;
                Ok((0..slot.len())
                    .map(|i| {
                        let c = slot.column(i);
                        (c.as_mut_ptr() as usize, c.len())
                    })
                    .collect())
            })
        }
        .map_err(err)?;
        for ((src, len), (dst, room)) in parts.into_iter().zip(slots) {
            if len != room {
                return Err(RaedError::new_err(format!(
                    "a column of {len} bytes for a slot of {room}: the schema and the chunk \
                        disagree"
                )));
            }
            // SAFETY: `src` holds `len` bytes (a C-contiguous array of the
            // column's dtype and shape, alive in `values`); `dst` is the
            // step's column in the chunk the writer holds on loan, `room`
            // bytes, until its next call. They do not overlap (Python
            // memory and the loaned chunk), and the GIL is held, so no
            // Python thread writes `src` meanwhile.
            unsafe { std::ptr::copy_nonoverlapping(src, dst as *mut u8, len) };
        }
        // Checked as the daemon checks it (finite floats, a discount in
        // [0, 1]): a step that is not is taken back, and this call raises.
        w.commit_step().map_err(err)
    }

    /// Begins the next step and returns writable numpy views of its
    /// columns in the loaned chunk (zeroed), in `columns()` order. They stay
    /// writable until the writer's next call, which makes them read-only.
    fn begin_step<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyList>> {
        let py = slf.py();
        let mut me = slf.borrow_mut();
        me.retire_views(py)?;
        let w = me.live()?;
        // SAFETY: `next_step` touches the writer's own chunk alone.
        let ptrs: Vec<usize> = unsafe {
            without_gil(py, || -> Result<Vec<usize>, IpcError> {
                let mut slot = w.next_step()?;
                Ok((0..slot.len()).map(|i| slot.column(i).as_mut_ptr() as usize).collect())
            })
        }
        .map_err(err)?;
        let cols = me.cols.clone();
        drop(me);
        let out = PyList::empty(py);
        let mut views = Vec::with_capacity(cols.len());
        for (p, (_, d, shape, _)) in ptrs.into_iter().zip(&cols) {
            // SAFETY: the column's bytes of this step lie in the chunk the
            // writer holds on loan until its next call (which retires these
            // views); the owner (the writer) keeps the mapping alive. The
            // chunk's columns are aligned to their element size.
            let a = unsafe { view(py, *d, shape, p as *const u8, true, slf.as_any())? };
            views.push(a.clone().unbind());
            out.append(a)?;
        }
        slf.borrow_mut().views = views;
        Ok(out)
    }

    /// Ends the episode at its last step (which holds the final
    /// observation): terminal, or truncated (bootstrapped from).
    fn end_episode(&mut self, py: Python<'_>, terminal: bool) -> PyResult<()> {
        self.retire_views(py)?;
        let end = if terminal { EpisodeEnd::Terminal } else { EpisodeEnd::Truncated };
        let w = self.live()?;
        // SAFETY: the writer sends its own chunks; the step views handed
        // to Python were made read-only above.
        unsafe { without_gil(py, || w.end_episode(end)) }.map_err(err)
    }

    /// Sends the steps gathered so far (the episode stays open).
    fn flush(&mut self, py: Python<'_>) -> PyResult<()> {
        self.retire_views(py)?;
        let w = self.live()?;
        // SAFETY: as in `end_episode`.
        unsafe { without_gil(py, || w.flush()) }.map_err(err)
    }

    /// Waits until the daemon has every chunk sent so far.
    fn sync(&mut self, py: Python<'_>) -> PyResult<()> {
        self.retire_views(py)?;
        let w = self.live()?;
        // SAFETY: as in `end_episode`.
        unsafe { without_gil(py, || w.sync()) }.map_err(err)
    }

    /// Sends what is pending and waits until the daemon has it all; an
    /// episode still open stays open (the daemon ends it truncated when the
    /// experiment closes). A second close does nothing.
    fn close(&mut self, py: Python<'_>) -> PyResult<()> {
        self.retire_views(py)?;
        match self.w.take() {
            // SAFETY: as in `end_episode`.
            Some(w) => unsafe { without_gil(py, || w.close()) }.map_err(err),
            None => Ok(()),
        }
    }

    #[getter]
    fn actor_id(&mut self) -> PyResult<u64> {
        Ok(self.live()?.actor_id())
    }
    #[getter]
    fn episode(&mut self) -> PyResult<u64> {
        Ok(self.live()?.episode())
    }
    #[getter]
    fn steps_sent(&mut self) -> PyResult<u64> {
        Ok(self.live()?.steps_sent)
    }
    #[getter]
    fn closed(&self) -> bool {
        self.w.is_none()
    }
    /// The params version the acting policy was built from (None: no
    /// learner's policy): every chunk sent after this names it, for the
    /// daemon's policy lag.
    fn set_policy_version(&mut self, version: Option<u64>) -> PyResult<()> {
        self.live()?.set_policy_version(version);
        Ok(())
    }
}

/// A stream of mixed batches of one experiment (see `raed.Stream`).
#[pyclass(unsendable, module = "raed._raed")]
struct Stream {
    s: Option<BatchStream>,
    info: String,
    arrays: Arrays,
    batch_size: usize,
    /// The error of a signal handler (KeyboardInterrupt on Ctrl-C) that
    /// ended a wait in `next`, to raise in its place.
    signalled: Signalled,
    /// Its batches let go on other threads, dropped here at each call.
    returns: Returns,
}

impl Stream {
    /// Drops the batches let go on other threads (on this, the stream's).
    fn take_back(&self) {
        let returned = std::mem::take(&mut back(&self.returns).batches);
        drop(returned);
    }
}

impl Drop for Stream {
    fn drop(&mut self) {
        let returned = {
            let mut b = back(&self.returns);
            b.closed = true;
            std::mem::take(&mut b.batches)
        };
        drop(returned);
    }
}

type Signalled = std::sync::Arc<std::sync::Mutex<Option<PyErr>>>;

#[pymethods]
impl Stream {
    /// `spec`: JSON of the client's `StreamSpec`; `timeout`: seconds any
    /// wait for a batch may take.
    #[new]
    fn new(py: Python<'_>, client: &Client, spec: &str, timeout: f64) -> PyResult<Stream> {
        let spec: StreamSpec = serde_json::from_str(spec)
            .map_err(|e| PyValueError::new_err(format!("bad stream spec: {e}")))?;
        if !(timeout.is_finite() && timeout > 0.0) {
            return Err(PyValueError::new_err(format!(
                "timeout {timeout}: must be a positive number of seconds"
            )));
        }
        // SAFETY: the spec was parsed from the Python string already.
        let s = unsafe {
            without_gil(py, || {
                BatchStream::open(&client.control, spec, Duration::from_secs_f64(timeout))
            })
        }
        .map_err(err)?;
        let mut s = s;
        // Ctrl-C while `next` waits: Python's handlers run (with the GIL
        // taken back for the check) about every 50 ms of the wait, and the
        // error one raises ends it.
        let signalled = Signalled::default();
        let slot = signalled.clone();
        s.set_interrupt(Box::new(move || {
            Python::attach(|py| match py.check_signals() {
                Ok(()) => false,
                Err(e) => {
                    *slot.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
                    true
                }
            })
        }));
        let info = serde_json::to_string(s.info()).expect("stream info serialises");
        let l = s.layout();
        let arrays = std::sync::Arc::new(
            l.arrays.iter().map(|a| (a.name.clone(), a.dtype, a.shape.clone(), a.offset)).collect(),
        );
        let batch_size = l.batch_size;
        Ok(Stream { s: Some(s), info, arrays, batch_size, signalled, returns: Returns::default() })
    }

    /// The daemon's answer to the open: id, layout, schema, archives (JSON).
    fn info(&self) -> String {
        self.info.clone()
    }

    /// The next batch (waits at most the stream's timeout, without the GIL).
    fn next(&mut self, py: Python<'_>) -> PyResult<Batch> {
        self.take_back();
        let s =
            self.s.as_mut().ok_or_else(|| StreamClosedError::new_err("the stream is closed"))?;
        // SAFETY: the stream receives into its own shared memory; batches
        // Python holds stay as they are (each keeps its sample); its
        // interrupt check takes the GIL back before it calls Python.
        let got = unsafe { without_gil(py, || s.next()) }.map_err(|e| match e {
            IpcError::Interrupted => {
                let caught = self.signalled.lock().unwrap_or_else(|p| p.into_inner()).take();
                caught.unwrap_or_else(|| err(IpcError::Interrupted))
            }
            e => err(e),
        })?;
        Batch::new(got, self.arrays.clone(), self.batch_size, self.returns.clone())
    }

    /// Queues priority updates (sent with the next batch request; never
    /// blocks): `source` int32, `key` int64, `priority` float32, as long
    /// as each other.
    fn update_priorities(
        &mut self,
        source: PyReadonlyArray1<'_, i32>,
        key: PyReadonlyArray1<'_, i64>,
        priority: PyReadonlyArray1<'_, f32>,
    ) -> PyResult<()> {
        let s =
            self.s.as_mut().ok_or_else(|| StreamClosedError::new_err("the stream is closed"))?;
        let bad =
            |what: &str| PyValueError::new_err(format!("{what} must be a contiguous 1-D array"));
        let src = source.as_slice().map_err(|_| bad("source"))?;
        let k = key.as_slice().map_err(|_| bad("key"))?;
        let p = priority.as_slice().map_err(|_| bad("priority"))?;
        s.update_priorities(src, k, p).map_err(err)
    }

    /// Priority updates waiting for the next request.
    fn pending_updates(&self) -> usize {
        self.s.as_ref().map_or(0, BatchStream::pending_updates)
    }

    /// Closes the stream, telling the daemon, so that its slot is free at
    /// once (batches already received stay readable).
    fn close(&mut self, py: Python<'_>) -> PyResult<()> {
        self.take_back();
        match self.s.take() {
            // SAFETY: the closure uses the stream alone.
            Some(s) => unsafe { without_gil(py, || s.close()) }.map_err(err),
            None => Ok(()),
        }
    }
}

/// Batches let go on a thread other than their stream's, waiting for the
/// stream to drop them on its own (iceoryx2's ports are single-threaded).
#[derive(Default)]
struct Back {
    /// The stream is gone: what comes back now is leaked (the process's
    /// copy of shared memory the closed stream no longer uses).
    closed: bool,
    batches: Vec<ReceivedBatch>,
}

type Returns = std::sync::Arc<std::sync::Mutex<Back>>;

fn back(r: &Returns) -> std::sync::MutexGuard<'_, Back> {
    r.lock().unwrap_or_else(|p| p.into_inner())
}

/// A batch's response, on loan from its stream's thread.
struct Loan {
    owner: std::thread::ThreadId,
    got: std::mem::ManuallyDrop<ReceivedBatch>,
    returns: Returns,
}

// SAFETY: a `Loan` crosses threads, but its response is used only on the
// thread that received it: read there when the batch is made, dropped
// there (directly, or by the stream after a drop elsewhere moved it into
// `returns`; a move touches none of its state). `returns` is a mutex, and
// its last owner is either the stream (on its thread) or a loan dropped
// after the stream closed, when it holds no batch.
unsafe impl Send for Loan {}
// SAFETY: shared references read nothing of the response.
unsafe impl Sync for Loan {}

impl Drop for Loan {
    fn drop(&mut self) {
        // SAFETY: taken once, here, and never used after.
        let got = unsafe { std::mem::ManuallyDrop::take(&mut self.got) };
        if std::thread::current().id() == self.owner {
            drop(got);
            return;
        }
        let mut b = back(&self.returns);
        match b.closed {
            true => std::mem::forget(got),
            false => b.batches.push(got),
        }
    }
}

/// One batch in shared memory (see `raed.Batch`). Not bound to a thread:
/// its arrays can be read, and the batch let go, on any (a loader thread
/// that receives, a training thread that reads); its response goes back
/// to its stream's thread.
#[pyclass(module = "raed._raed")]
struct Batch {
    _loan: Loan,
    arrays: Arrays,
    batch_size: usize,
    index: u64,
    offline: u32,
    online: u32,
    env_steps: u64,
    /// The batch's address and bytes in the response.
    base: (usize, usize),
}

impl Batch {
    /// Reads a batch on its stream's thread.
    fn new(
        got: ReceivedBatch,
        arrays: Arrays,
        batch_size: usize,
        returns: Returns,
    ) -> PyResult<Batch> {
        let base = {
            let b = got.batch().map_err(err)?;
            let first = arrays.first().map(|a| a.0.as_str()).unwrap_or("source");
            let bytes = b.bytes(first).map_err(|e| RaedError::new_err(e.to_string()))?;
            let off = arrays.first().map_or(0, |a| a.3);
            (bytes.as_ptr() as usize - off, b.layout().total_len)
        };
        Ok(Batch {
            index: got.index,
            offline: got.offline,
            online: got.online,
            env_steps: got.env_steps,
            _loan: Loan {
                owner: std::thread::current().id(),
                got: std::mem::ManuallyDrop::new(got),
                returns,
            },
            arrays,
            batch_size,
            base,
        })
    }

    fn base(&self) -> PyResult<(*const u8, usize)> {
        Ok((self.base.0 as *const u8, self.base.1))
    }
}

#[pymethods]
impl Batch {
    #[getter]
    fn index(&self) -> u64 {
        self.index
    }
    /// Offline items (the first `offline` of the batch).
    #[getter]
    fn offline(&self) -> u32 {
        self.offline
    }
    /// Online items (the rest).
    #[getter]
    fn online(&self) -> u32 {
        self.online
    }
    /// The experiment's environment steps when the daemon sampled it.
    #[getter]
    fn env_steps(&self) -> u64 {
        self.env_steps
    }
    fn __len__(&self) -> usize {
        self.batch_size
    }
    /// (address, bytes) of the batch in the shared-memory response.
    fn buffer_range(&self) -> PyResult<(usize, usize)> {
        let (p, n) = self.base()?;
        Ok((p as usize, n))
    }
    fn keys(&self) -> Vec<String> {
        self.arrays.iter().map(|a| a.0.clone()).collect()
    }

    /// Every array, as read-only numpy views of the shared memory.
    fn arrays<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyDict>> {
        let py = slf.py();
        let me = slf.borrow();
        let (base, _) = me.base()?;
        let d = PyDict::new(py);
        for (name, dt, shape, off) in me.arrays.iter() {
            // SAFETY: the layout puts this array `off` bytes into the batch,
            // 64-byte aligned, inside the response that `slf` holds on loan
            // for as long as the view (whose base it is) lives.
            let a = unsafe { view(py, *dt, shape, base.add(*off), false, slf.as_any())? };
            d.set_item(name, a)?;
        }
        Ok(d)
    }

    fn __getitem__<'py>(slf: &Bound<'py, Self>, name: &str) -> PyResult<Bound<'py, PyAny>> {
        let py = slf.py();
        let me = slf.borrow();
        let (base, _) = me.base()?;
        let (_, dt, shape, off) = me
            .arrays
            .iter()
            .find(|a| a.0 == name)
            .ok_or_else(|| pyo3::exceptions::PyKeyError::new_err(name.to_string()))?;
        // SAFETY: as in `arrays`.
        unsafe { view(py, *dt, shape, base.add(*off), false, slf.as_any()) }
    }
}

/// Publishes policy parameters on an experiment's params channel.
#[pyclass(unsendable, module = "raed._raed")]
struct ParamsWriter {
    p: ParamsPublisher,
}

#[pymethods]
impl ParamsWriter {
    #[new]
    fn new(root: PathBuf, experiment: &str) -> PyResult<ParamsWriter> {
        Ok(ParamsWriter { p: ParamsPublisher::open(&root, experiment).map_err(err)? })
    }
    /// Publishes `data` as version `version`.
    fn publish(&self, version: u64, data: &[u8]) -> PyResult<()> {
        self.p.publish(version, data).map_err(err)
    }
    /// Hands the newest parameters to readers that joined since.
    fn refresh(&self) -> PyResult<()> {
        self.p.refresh().map_err(err)
    }
}

/// Reads the newest parameters of an experiment.
#[pyclass(unsendable, module = "raed._raed")]
struct ParamsListener {
    r: ParamsReader,
}

#[pymethods]
impl ParamsListener {
    #[new]
    fn new(root: PathBuf, experiment: &str) -> PyResult<ParamsListener> {
        Ok(ParamsListener { r: ParamsReader::open(&root, experiment).map_err(err)? })
    }
    /// (version, bytes) of the newest parameters published since the last
    /// call, or None. Never blocks.
    fn latest<'py>(&mut self, py: Python<'py>) -> PyResult<Option<(u64, Bound<'py, PyBytes>)>> {
        Ok(self.r.latest().map_err(err)?.map(|(v, b)| (v, PyBytes::new(py, &b))))
    }
    #[getter]
    fn version(&self) -> Option<u64> {
        self.r.version()
    }
}

/// An archive opened by memory map (read-only).
#[pyclass(unsendable, module = "raed._raed")]
struct ArchiveReader {
    a: Archive,
}

#[pymethods]
impl ArchiveReader {
    #[new]
    fn new(dir: PathBuf) -> PyResult<ArchiveReader> {
        Ok(ArchiveReader {
            a: Archive::open(&dir).map_err(|e| ArchiveError::new_err(e.to_string()))?,
        })
    }
    #[getter]
    fn id(&self) -> String {
        self.a.id().to_string()
    }
    #[getter]
    fn steps(&self) -> u64 {
        self.a.steps()
    }
    #[getter]
    fn sealed(&self) -> bool {
        self.a.is_sealed()
    }
    fn schema(&self) -> String {
        schema_json(self.a.schema())
    }
    /// The archive's metadata (experiment, lineage, tags, ...) as JSON.
    fn meta(&self) -> String {
        serde_json::to_string(self.a.meta()).expect("meta serialises")
    }
    /// Committed episodes: (position, first_step, length, terminal, return).
    fn episodes(&self) -> PyResult<Vec<EpisodeRow>> {
        let r = self.a.records().map_err(|e| ArchiveError::new_err(e.to_string()))?;
        Ok(r.iter()
            .map(|e| {
                (
                    e.position,
                    e.first_step,
                    e.length,
                    e.end == EpisodeEnd::Terminal,
                    e.episode_return,
                )
            })
            .collect())
    }
    /// One column of every committed step, `[steps, *shape]`, a read-only
    /// view of the mapped file.
    fn column<'py>(slf: &Bound<'py, Self>, name: &str) -> PyResult<Bound<'py, PyAny>> {
        let py = slf.py();
        let me = slf.borrow();
        let f =
            me.a.schema()
                .columns()
                .into_iter()
                .find(|f| f.name == name)
                .ok_or_else(|| pyo3::exceptions::PyKeyError::new_err(name.to_string()))?;
        let bytes =
            me.a.column_by_name(name)
                .ok_or_else(|| pyo3::exceptions::PyKeyError::new_err(name.to_string()))?;
        let steps = me.a.steps() as usize;
        let n = steps * f.stride();
        if bytes.len() < n {
            return Err(ArchiveError::new_err(format!(
                "column {name}: {} bytes mapped, {n} committed",
                bytes.len()
            )));
        }
        let mut shape = vec![steps];
        shape.extend(&f.shape);
        if steps == 0 || (bytes.as_ptr() as usize) % f.dtype.size() != 0 {
            // Nothing mapped (or, never in practice, misaligned): a copy.
            let out = numpy::PyArray1::<u8>::from_slice(py, &bytes[..n]);
            return out
                .call_method1("view", (descr(py, f.dtype),))?
                .call_method1("reshape", (shape,));
        }
        // SAFETY: `n` bytes of committed steps lie at the mapping, which the
        // archive (owned by `slf`, the view's base) keeps mapped; committed
        // steps never change.
        unsafe { view(py, f.dtype, &shape, bytes.as_ptr(), false, slf.as_any()) }
    }
}

/// Writes a new archive outside any experiment (`raed import`): built in a
/// staging directory under the root (`.import-*`, never listed as an
/// archive), moved into `archives/` only once sealed, removed on `abort`,
/// on an error of `seal` or when dropped unsealed. So an import that fails
/// leaves no half-written archive.
#[pyclass(unsendable, module = "raed._raed")]
struct ArchiveWriter {
    w: Option<raed_client::archive::ArchiveWriter>,
    staging: PathBuf,
    root: PathBuf,
}

impl ArchiveWriter {
    fn writer(&mut self) -> PyResult<&mut raed_client::archive::ArchiveWriter> {
        self.w
            .as_mut()
            .ok_or_else(|| ArchiveError::new_err("the archive writer is sealed or aborted"))
    }
}

#[pymethods]
impl ArchiveWriter {
    /// `info`: JSON of the experiment info (name, task, algorithm, seed,
    /// tags); `schema`: its text form; `source`: JSON of the data source.
    #[new]
    fn new(root: PathBuf, info: &str, schema: &str, source: &str) -> PyResult<ArchiveWriter> {
        let info: raed_client::archive::ExperimentInfo = serde_json::from_str(info)
            .map_err(|e| PyValueError::new_err(format!("bad experiment info: {e}")))?;
        let source: raed_client::archive::DataSource = serde_json::from_str(source)
            .map_err(|e| PyValueError::new_err(format!("bad data source: {e}")))?;
        let schema =
            Schema::parse(schema).map_err(|e| PyValueError::new_err(format!("bad schema: {e}")))?;
        let staging = root.join(format!(
            ".import-{}-{:08x}",
            std::process::id(),
            raed_client::rng::Rng::new(
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as u64)
            )
            .next_u64() as u32
        ));
        let opts = raed_client::archive::WriterOptions::new(false);
        match raed_client::archive::ArchiveWriter::create_from(
            &staging,
            info,
            schema,
            opts,
            Some(source),
        ) {
            Ok(w) => Ok(ArchiveWriter { w: Some(w), staging, root }),
            Err(e) => {
                let _ = std::fs::remove_dir_all(&staging);
                Err(ArchiveError::new_err(e.to_string()))
            }
        }
    }

    #[getter]
    fn id(&mut self) -> PyResult<String> {
        Ok(self.writer()?.id().to_string())
    }

    /// Appends one episode, or one part of it: `columns` holds every
    /// column of the schema but `flags`, in order, each the raw bytes (1-D
    /// uint8) of its `length` steps; `terminal` says how it ended. A part
    /// holds the episode's steps from `at` on, and the one that is `last`
    /// commits it (its record's position is returned; the others return
    /// None). The archive checks each part (sizes, finite values,
    /// discounts) and names what misfits.
    #[pyo3(signature = (columns, length, terminal, at = 0, last = true))]
    fn append_episode(
        &mut self,
        columns: Vec<PyReadonlyArray1<'_, u8>>,
        length: usize,
        terminal: bool,
        at: u64,
        last: bool,
    ) -> PyResult<Option<u64>> {
        let w = self.writer()?;
        let cols: Vec<&[u8]> =
            columns.iter().map(|c| c.as_slice()).collect::<Result<_, _>>().map_err(|_| {
                PyValueError::new_err("columns must be contiguous 1-D uint8 arrays")
            })?;
        let want = w.schema().columns().len() - 1;
        if cols.len() != want {
            return Err(PyValueError::new_err(format!(
                "{} columns given, the schema has {want} besides flags",
                cols.len()
            )));
        }
        for (c, f) in cols.iter().zip(w.schema().columns()) {
            if c.len() != length * f.stride() {
                return Err(PyValueError::new_err(format!(
                    "column {}: {} bytes for {length} steps of {} bytes",
                    f.name,
                    c.len(),
                    f.stride()
                )));
            }
        }
        // The daemon's rule for actors' steps: every f32 and f64 value
        // finite, observations included (the writer checks rewards and
        // discounts itself).
        let steps = raed_client::steps::Steps { len: length, columns: cols.clone() };
        if let Err(raed_client::steps::StepsError::NotFinite { field, element }) =
            steps.check_finite(w.schema())
        {
            let per = w
                .schema()
                .columns()
                .iter()
                .find(|f| f.name == field)
                .map_or(1, |f| (f.stride() / f.dtype.size()).max(1));
            return Err(PyValueError::new_err(format!(
                "step {}: `{field}` holds a value that is not finite (NaN or an infinity), which \
                    the daemon refuses from actors too",
                at + (element / per) as u64
            )));
        }
        // The flags of steps at..at + length of the episode.
        let mut flags = vec![0u8; length];
        if let (Some(f), 0) = (flags.first_mut(), at) {
            *f |= raed_client::schema::FLAG_FIRST;
        }
        if let (Some(f), true) = (flags.last_mut(), last) {
            *f |= raed_client::schema::FLAG_LAST
                | if terminal { raed_client::schema::FLAG_TERMINAL } else { 0 };
        }
        let mut cols = cols;
        cols.push(&flags);
        let rec = w
            .append_episode_part(&raed_client::steps::Steps { len: length, columns: cols }, 0, 0)
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok(rec.map(|r| r.position))
    }

    /// Seals the archive (synced to disk), moves it into the root's
    /// `archives/` and returns its id.
    fn seal(&mut self) -> PyResult<String> {
        let w = self
            .w
            .take()
            .ok_or_else(|| ArchiveError::new_err("the archive writer is sealed or aborted"))?;
        let (id, dir) = (w.id().to_string(), w.dir().to_path_buf());
        let result = (|| -> Result<(), String> {
            // Sealing syncs every file.
            w.seal().map_err(|e| e.to_string())?;
            let archives = self.root.join("archives");
            std::os::unix::fs::DirBuilderExt::mode(
                std::fs::DirBuilder::new().recursive(true),
                0o700,
            )
            .create(&archives)
            .map_err(|e| format!("{}: {e}", archives.display()))?;
            let to = archives.join(&id);
            std::fs::rename(&dir, &to)
                .map_err(|e| format!("cannot move {} to {}: {e}", dir.display(), to.display()))?;
            std::fs::File::open(&archives).and_then(|d| d.sync_all()).map_err(|e| e.to_string())
        })();
        let _ = std::fs::remove_dir_all(&self.staging);
        result.map(|_| id).map_err(ArchiveError::new_err)
    }

    /// Drops the archive being written: nothing of it stays.
    fn abort(&mut self) {
        self.w = None;
        let _ = std::fs::remove_dir_all(&self.staging);
    }
}

impl Drop for ArchiveWriter {
    fn drop(&mut self) {
        if self.w.take().is_some() {
            let _ = std::fs::remove_dir_all(&self.staging);
        }
    }
}

#[pymodule]
fn _raed(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_function(wrap_pyfunction!(parse_schema, m)?)?;
    m.add_function(wrap_pyfunction!(parse_selector, m)?)?;
    m.add_function(wrap_pyfunction!(default_root, m)?)?;
    m.add_class::<Client>()?;
    m.add_class::<Writer>()?;
    m.add_class::<Stream>()?;
    m.add_class::<Batch>()?;
    m.add_class::<ParamsWriter>()?;
    m.add_class::<ParamsListener>()?;
    m.add_class::<ArchiveReader>()?;
    m.add_class::<ArchiveWriter>()?;
    m.add("RaedError", py.get_type::<RaedError>())?;
    m.add("NoDaemonError", py.get_type::<NoDaemonError>())?;
    m.add("DaemonGoneError", py.get_type::<DaemonGoneError>())?;
    m.add("RefusedError", py.get_type::<RefusedError>())?;
    m.add("StreamClosedError", py.get_type::<StreamClosedError>())?;
    m.add("NoBatchError", py.get_type::<NoBatchError>())?;
    m.add("RaedTimeoutError", py.get_type::<RaedTimeoutError>())?;
    m.add("RaedPermissionError", py.get_type::<RaedPermissionError>())?;
    m.add("ArchiveError", py.get_type::<ArchiveError>())?;
    Ok(())
}
