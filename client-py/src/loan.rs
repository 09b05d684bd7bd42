//! A check request loaned from shared memory, seen from Python as numpy views.
//!
//! The views point straight into the request's payload (no copy). Their numpy `base` is the
//! [`Loan`], which keeps the request (until it is sent) and the connection (so the shared
//! memory stays mapped) alive. When the loan ends — sent by `check`, released, or its episode
//! ended — every view handed out is invalidated in place: its first dimension becomes 0 and it
//! turns read-only, so indexing it raises, filling it raises, and nothing can read or write the
//! memory the daemon now owns.

use std::sync::{Mutex, MutexGuard};

use numpy::ndarray::{ArrayView1, ArrayView2, ArrayView3};
use numpy::npyffi::{self, NPY_ARRAY_UPDATE_ALL, NPY_ARRAY_WRITEABLE, PY_ARRAY_API};
use numpy::{PyArray1, PyArray2, PyArray3, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyWeakrefReference;
use sentinel_client::{CheckBuffer, Monitor};

use crate::errors::invalid;

/// Which part of the payload a view shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Part {
    Batch,
    Executed,
    Scalars,
}

/// A loaned check request. Fill `batch` (and `executed`, `scalars`) in place, then pass the
/// batch view to `Episode.check`. Create it with `Episode.loan`.
#[pyclass(module = "sentinel._native", frozen)]
pub struct Loan {
    buffer: Mutex<Option<CheckBuffer>>,
    /// Weak references to every view handed out, to invalidate them when the loan ends.
    views: Mutex<Vec<(Part, Py<PyWeakrefReference>)>>,
    /// Keeps the client ports, and so the mapped shared memory, alive while any view exists.
    _monitor: Monitor,
    pub(crate) episode_id: u64,
    dims: [usize; 3],
    scalars: usize,
    has_executed: bool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Loan {
    /// A loan of `buffer` for an episode of `[batch, horizon, action_dim]` with `scalars` scalars.
    pub(crate) fn new(
        buffer: CheckBuffer,
        monitor: Monitor,
        episode_id: u64,
        dims: [usize; 3],
        scalars: usize,
        has_executed: bool,
    ) -> Self {
        Self {
            buffer: Mutex::new(Some(buffer)),
            views: Mutex::new(Vec::new()),
            _monitor: monitor,
            episode_id,
            dims,
            scalars,
            has_executed,
        }
    }

    /// Ends the loan: invalidates its views and gives back the request (`None` if it had ended).
    pub(crate) fn finish(&self, py: Python<'_>) -> Option<CheckBuffer> {
        let buffer = lock(&self.buffer).take();
        for (_, weak) in lock(&self.views).drain(..) {
            if let Some(view) = weak.bind(py).upgrade() {
                invalidate(py, &view);
            }
        }
        buffer
    }

    /// The request, for sending; `InvalidInput` when the loan has ended.
    pub(crate) fn take(&self, py: Python<'_>) -> PyResult<CheckBuffer> {
        self.finish(py).ok_or_else(|| {
            invalid(
                "this loaned array's loan has ended (it was sent by check(), released, or its episode ended); \
                 call ep.loan() for a new one",
            )
        })
    }

    /// A view of `part`, reusing a live one.
    fn view<'py>(slf: &Bound<'py, Self>, part: Part) -> PyResult<Option<Bound<'py, PyAny>>> {
        let py = slf.py();
        let this = slf.get();
        let mut buffer = lock(&this.buffer);
        let Some(buffer) = buffer.as_mut() else {
            return Err(invalid("this loan has ended; call ep.loan() for a new one"));
        };
        let mut views = lock(&this.views);
        if let Some(view) = views.iter().filter(|(p, _)| *p == part).find_map(|(_, w)| w.bind(py).upgrade()) {
            return Ok(Some(view));
        }
        let [b, h, a] = this.dims;
        let container = slf.clone().into_any();
        // SAFETY: the pointers lie in the loaned request's payload, which lives (mapped, and
        // owned by this loan) as long as `container` — the view's numpy base — and the loan is
        // not finished; `finish` invalidates every view before the request is sent or dropped.
        let view: Bound<'py, PyAny> = unsafe {
            match part {
                Part::Batch => {
                    let ptr = buffer.batch_mut().as_mut_ptr();
                    let v = ArrayView3::from_shape_ptr((b, h, a), ptr.cast_const());
                    PyArray3::borrow_from_array(&v, container).into_any()
                }
                Part::Executed => {
                    let Some(exec) = buffer.executed_mut() else { return Ok(None) };
                    let v = ArrayView2::from_shape_ptr((h, a), exec.as_mut_ptr().cast_const());
                    PyArray2::borrow_from_array(&v, container).into_any()
                }
                Part::Scalars => {
                    let s = buffer.scalars_mut();
                    if s.is_empty() {
                        return Ok(None);
                    }
                    let v = ArrayView1::from_shape_ptr(s.len(), s.as_mut_ptr().cast_const());
                    PyArray1::borrow_from_array(&v, container).into_any()
                }
            }
        };
        views.push((part, PyWeakrefReference::new(&view)?.unbind()));
        Ok(Some(view))
    }
}

/// Makes a view unusable in place: no elements (first dimension 0) and read-only.
fn invalidate(py: Python<'_>, view: &Bound<'_, PyAny>) {
    let Ok(array) = view.cast::<PyUntypedArray>() else { return };
    let raw = array.as_array_ptr();
    // SAFETY: `raw` is a live ndarray we created (we hold a reference); shrinking its first
    // dimension to 0 only narrows what it may touch, and UpdateFlags recomputes contiguity.
    unsafe {
        let fields = npyffi::_PyArray_GET_ITEM_DATA(raw);
        (*fields).flags &= !NPY_ARRAY_WRITEABLE;
        if (*fields).nd > 0 {
            *(*fields).dimensions = 0;
        }
        PY_ARRAY_API.PyArray_UpdateFlags(py, raw, NPY_ARRAY_UPDATE_ALL);
    }
}

#[pymethods]
impl Loan {
    /// The batch `[B, h, A]` float32, writable, in shared memory (zero-filled at loan).
    #[getter]
    fn batch<'py>(slf: &Bound<'py, Self>) -> PyResult<Option<Bound<'py, PyAny>>> {
        Loan::view(slf, Part::Batch)
    }

    /// The executed chunk `[h, A]` float32, if loaned with room for it.
    #[getter]
    fn executed<'py>(slf: &Bound<'py, Self>) -> PyResult<Option<Bound<'py, PyAny>>> {
        Loan::view(slf, Part::Executed)
    }

    /// The `[S]` float32 scalars, if the episode has any.
    #[getter]
    fn scalars<'py>(slf: &Bound<'py, Self>) -> PyResult<Option<Bound<'py, PyAny>>> {
        Loan::view(slf, Part::Scalars)
    }

    /// Whether the loan still holds its request.
    #[getter]
    fn active(&self) -> bool {
        lock(&self.buffer).is_some()
    }

    /// Whether the request has room for the executed chunk.
    #[getter]
    fn has_executed(&self) -> bool {
        self.has_executed
    }

    /// The number of scalars the request carries.
    #[getter]
    fn scalar_count(&self) -> usize {
        self.scalars
    }

    /// The episode id the loan was made for.
    #[getter]
    fn episode_id(&self) -> u64 {
        self.episode_id
    }

    /// Gives the request back unsent and invalidates the views. Idempotent.
    fn release(&self, py: Python<'_>) {
        drop(self.finish(py));
    }
}
