//! STAC: statistical distances between the action distributions of consecutive policy queries.
//!
//! One [`StacWorkspace`] per episode (or per task shape) holds every buffer the computation
//! needs, so a query allocates nothing. Per query it
//! 1. packs the overlap of both batches (`prev[:, k..h, kept]`, `curr[:, 0..h-k, kept]`),
//!    reading the batches in place where they lie (a GEMM packs its operands the same way),
//!    prev centred on its own mean, curr once on its own mean and once on prev's (centring
//!    keeps float32 squared distances free of cancellation; each block is formed from packs
//!    centred where its points lie);
//! 2. forms the squared-distance matrices `Dxx`, `Dyy` (upper triangles) and `Dxy` shared by
//!    all three distances, with register-tiled dot products;
//! 3. picks `gamma` and the KDE bandwidth (median by bracketed selection, `lambda_max` by
//!    Lanczos on the smaller of the covariance and the Gram, both about the pooled mean);
//! 4. sums the kernels with a vectorised `exp`, taken as `2^(c d)` with the scale in base 2
//!    (MMD), and a log-sum-exp (KDE KL).
//!
//! What depends on prev alone (its pack, `Dxx`, `Dxx`'s values sorted for the median, its
//! scatter for the formed covariance, its self-kernel sums when the scales are fixed) can be
//! done ahead, in the idle time after the previous verdict: [`StacWorkspace::prepare_next`], then
//! [`StacWorkspace::distances_from_prepared`] at the next query, bit-identical to
//! [`StacWorkspace::distances`].
//!
//! The formulas are the paper's (docs/sentineld.md, "Task settings: presets and kernel scales",
//! states them; tests/python/reference.py computes them in NumPy): biased MMD^2 with diagonals, forward KL
//! `mean_y[log p(y) - log q(y)]` and reverse KL `mean_x[log q(x) - log p(x)]` with `p` the
//! KDE fitted on curr and `q` the KDE fitted on prev (resubstitution).

mod geometry;
mod kernels;
mod median;
mod settings;
mod spectral;
mod workspace;

pub use geometry::{BatchShapeError, ChunkBatch, GeometryError, OverlapGeometry, Side};
pub use settings::{BandwidthRule, GammaRule, RuleError, StacSettings};
pub use workspace::{DEFAULT_MIN_PARALLEL_WORK, StacDistances, StacError, StacWorkspace, splits_over_threads};
