//! Which part of two consecutive action batches STAC compares, and views onto those batches.

use serde::{Deserialize, Serialize};

/// The shape of one task's action chunks and which part of them STAC compares.
///
/// Between query `t - k` ("prev") and query `t` ("curr") the overlapping actions are
/// `prev[:, k..h, kept]` and `curr[:, 0..h-k, kept]`; each sample's overlap is one vector of
/// `D = (h - k) * kept.len()` floats.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct OverlapGeometry {
    horizon: usize,
    exec: usize,
    action_dim: usize,
    kept: Vec<usize>,
}

/// A geometry that cannot describe an overlap.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GeometryError {
    /// The execution horizon must satisfy `1 <= k < h`.
    #[error("execution horizon k = {k} must satisfy 1 <= k < h = {h}")]
    Horizons { h: usize, k: usize },
    /// The action dimension must be at least 1.
    #[error("action_dim must be at least 1")]
    NoActionDims,
    /// A kept index is out of range, repeated, or the mask keeps nothing.
    #[error("mask {mask:?} is invalid for action_dim = {action_dim}: {why}")]
    Mask { mask: Vec<usize>, action_dim: usize, why: &'static str },
}

impl OverlapGeometry {
    /// A geometry with prediction horizon `h`, execution horizon `k`, `action_dim` dims per
    /// action and the kept dims (`None`: all of them). Kept indices are sorted here.
    pub fn new(h: usize, k: usize, action_dim: usize, kept: Option<&[usize]>) -> Result<Self, GeometryError> {
        if k == 0 || k >= h {
            return Err(GeometryError::Horizons { h, k });
        }
        if action_dim == 0 {
            return Err(GeometryError::NoActionDims);
        }
        let kept = match kept {
            None => (0..action_dim).collect(),
            Some(mask) => {
                let mut kept = mask.to_vec();
                kept.sort_unstable();
                let bad = |why| GeometryError::Mask { mask: mask.to_vec(), action_dim, why };
                if kept.is_empty() {
                    return Err(bad("it keeps no dimension"));
                }
                if kept.windows(2).any(|w| w[0] == w[1]) {
                    return Err(bad("an index is repeated"));
                }
                if *kept.last().unwrap() >= action_dim {
                    return Err(bad("an index is out of range"));
                }
                kept
            }
        };
        Ok(Self { horizon: h, exec: k, action_dim, kept })
    }

    /// Prediction horizon `h`.
    pub fn horizon(&self) -> usize {
        self.horizon
    }
    /// Execution horizon `k`.
    pub fn exec(&self) -> usize {
        self.exec
    }
    /// Dims per action, before the mask.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    /// The kept action dims, sorted.
    pub fn kept(&self) -> &[usize] {
        &self.kept
    }
    /// Overlapping steps `h - k`.
    pub fn overlap_steps(&self) -> usize {
        self.horizon - self.exec
    }
    /// Flattened overlap dimension `D = (h - k) * |kept|`.
    pub fn dim(&self) -> usize {
        self.overlap_steps() * self.kept.len()
    }
    /// Floats in one chunk, `h * action_dim`.
    pub fn chunk_len(&self) -> usize {
        self.horizon * self.action_dim
    }
    /// Whether every action dim is kept.
    pub fn keeps_all(&self) -> bool {
        self.kept.len() == self.action_dim
    }
}

/// A borrowed batch of `B` action chunks, `B x h x |A|` float32 in C order. It never copies:
/// the daemon builds one straight over a request's shared-memory payload.
#[derive(Debug, Clone, Copy)]
pub struct ChunkBatch<'a> {
    data: &'a [f32],
    batch: usize,
}

/// A batch whose length does not match its declared shape.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("action batch holds {got} floats, expected B x h x |A| = {batch} x {chunk_len} = {expected}")]
pub struct BatchShapeError {
    pub got: usize,
    pub batch: usize,
    pub chunk_len: usize,
    pub expected: usize,
}

impl<'a> ChunkBatch<'a> {
    /// A view of `batch` chunks of `geometry`'s shape over `data`.
    pub fn new(data: &'a [f32], batch: usize, geometry: &OverlapGeometry) -> Result<Self, BatchShapeError> {
        let chunk_len = geometry.chunk_len();
        let expected = batch * chunk_len;
        if data.len() != expected || batch == 0 {
            return Err(BatchShapeError { got: data.len(), batch, chunk_len, expected });
        }
        Ok(Self { data, batch })
    }
    /// Number of chunks `B`.
    pub fn batch(&self) -> usize {
        self.batch
    }
    /// The raw floats, `B x h x |A|`.
    pub fn data(&self) -> &'a [f32] {
        self.data
    }
    /// Chunk `b`, `h x |A|` floats.
    pub fn chunk(&self, b: usize) -> &'a [f32] {
        let n = self.data.len() / self.batch;
        &self.data[b * n..(b + 1) * n]
    }
}

/// Which of the two batches of a STAC evaluation something refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// The previous query's batch (its tail is compared).
    Prev,
    /// The current query's batch (its head is compared).
    Curr,
}

impl std::fmt::Display for Side {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Side::Prev => "previous",
            Side::Curr => "current",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geometry_checks_its_inputs() {
        assert!(OverlapGeometry::new(16, 16, 2, None).is_err());
        assert!(OverlapGeometry::new(16, 0, 2, None).is_err());
        assert!(OverlapGeometry::new(16, 8, 2, Some(&[2])).is_err());
        assert!(OverlapGeometry::new(16, 8, 2, Some(&[1, 1])).is_err());
        assert!(OverlapGeometry::new(16, 8, 2, Some(&[])).is_err());
        let g = OverlapGeometry::new(16, 4, 14, Some(&[13, 1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12])).unwrap();
        assert_eq!(g.dim(), 12 * 12);
        assert_eq!(g.kept()[0], 1);
        assert!(!g.keeps_all());
    }

    #[test]
    fn batch_checks_its_length() {
        let g = OverlapGeometry::new(4, 2, 3, None).unwrap();
        let data = vec![0.0f32; 2 * 12];
        assert!(ChunkBatch::new(&data, 2, &g).is_ok());
        assert!(ChunkBatch::new(&data[..23], 2, &g).is_err());
        assert!(ChunkBatch::new(&data, 3, &g).is_err());
    }
}
