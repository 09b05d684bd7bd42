//! Camera frames: the per-episode store that keeps only what a video can use, the video
//! I_0, I_{nu k}, I_{2 nu k}, ..., I_t, and JPEG + base64 encoding (done on the monitor's threads).

use std::sync::Arc;

use base64::Engine as _;
use jpeg_encoder::{ColorType, Encoder};

use crate::error::FrameError;

/// One RGB frame, row-major H x W x 3 `u8`, red first. The pixels are shared, not copied.
#[derive(Clone, PartialEq, Eq)]
pub struct Frame {
    height: usize,
    width: usize,
    pixels: Arc<[u8]>,
}

impl std::fmt::Debug for Frame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Frame({}x{} RGB)", self.height, self.width)
    }
}

impl Frame {
    /// Checks that `pixels` holds `height * width * 3` bytes of RGB (not BGR).
    pub fn new(height: usize, width: usize, pixels: impl Into<Arc<[u8]>>) -> Result<Frame, FrameError> {
        let pixels = pixels.into();
        if height == 0 || width == 0 || height > u16::MAX as usize || width > u16::MAX as usize {
            return Err(FrameError::BadSize { height, width });
        }
        let want = height * width * 3;
        if pixels.len() != want {
            return Err(FrameError::SizeMismatch { height, width, len: pixels.len(), want });
        }
        Ok(Frame { height, width, pixels })
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// The RGB bytes.
    pub fn pixels(&self) -> &[u8] {
        &self.pixels
    }
}

/// A frame and the environment step it was captured at.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StampedFrame {
    /// The environment step (the episode's time is `step / rate_hz`).
    pub step: i64,
    /// The image.
    pub frame: Frame,
}

/// The frames of one episode that a video can still use: one per `stride` steps (the first at or
/// after each multiple, counted from the first frame) plus the newest frame. Memory stays at
/// one frame per stride however often frames come.
#[derive(Debug)]
pub struct FrameStore {
    stride: i64,
    grid: Vec<StampedFrame>,
    newest: Option<StampedFrame>,
}

impl FrameStore {
    /// A store keeping one frame every `stride` environment steps (nu * k).
    pub fn new(stride: i64) -> FrameStore {
        FrameStore { stride: stride.max(1), grid: Vec::with_capacity(64), newest: None }
    }

    /// Adds the frame of `step`; steps must increase.
    pub fn push(&mut self, step: i64, frame: Frame) -> Result<(), FrameError> {
        if let Some(previous) = self.newest.as_ref().map(|f| f.step)
            && step <= previous
        {
            return Err(FrameError::OutOfOrder { step, previous });
        }
        let on_grid = match self.grid.last() {
            None => true,
            Some(last) => step >= last.step + self.stride,
        };
        let stamped = StampedFrame { step, frame };
        if on_grid {
            self.grid.push(stamped.clone());
        }
        self.newest = Some(stamped);
        Ok(())
    }

    /// The newest step stored.
    pub fn newest_step(&self) -> Option<i64> {
        self.newest.as_ref().map(|f| f.step)
    }

    /// The video I_0, I_{stride}, ..., I_t: the grid frames and the newest frame, thinned evenly to
    /// `max_frames` (0: no limit) keeping the first and the newest.
    pub fn video(&self, max_frames: usize) -> Vec<StampedFrame> {
        let mut video: Vec<StampedFrame> = self.grid.clone();
        if let Some(newest) = &self.newest
            && video.last().map(|f| f.step) != Some(newest.step)
        {
            video.push(newest.clone());
        }
        thin(video, max_frames)
    }

    /// The newest frame (I_t), for the Image QA prompt.
    pub fn newest(&self) -> Option<StampedFrame> {
        self.newest.clone()
    }

    /// Drops every frame (the episode ended).
    pub fn clear(&mut self) {
        self.grid = Vec::new();
        self.newest = None;
    }
}

/// The video of recorded frames (steps increasing) up to `until_step`, built as [`FrameStore`] would.
pub fn video_of(frames: &[StampedFrame], stride: i64, until_step: i64, max_frames: usize) -> Vec<StampedFrame> {
    let mut store = FrameStore::new(stride);
    for f in frames.iter().filter(|f| f.step <= until_step) {
        // Out-of-order frames in a recording are skipped rather than failing the whole video.
        let _ = store.push(f.step, f.frame.clone());
    }
    store.video(max_frames)
}

/// `frames` thinned evenly to at most `max` (0: all), keeping the first and the last.
pub fn thin<T>(frames: Vec<T>, max: usize) -> Vec<T> {
    let n = frames.len();
    if max == 0 || n <= max {
        return frames;
    }
    let max = max.max(2);
    // Index i of the output takes round(i * (n - 1) / (max - 1)): strictly increasing, 0 and n - 1 included.
    let keep: Vec<usize> = (0..max).map(|i| (i * (n - 1) + (max - 1) / 2) / (max - 1)).collect();
    frames.into_iter().enumerate().filter(|(i, _)| keep.binary_search(i).is_ok()).map(|(_, f)| f).collect()
}

/// A frame encoded for an API: base64 of a baseline JPEG.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncodedImage {
    /// Rows of the JPEG.
    pub height: usize,
    /// Columns of the JPEG.
    pub width: usize,
    /// Standard base64 (with padding) of the JPEG file.
    pub base64: String,
}

impl EncodedImage {
    /// The MIME type of the encoded file.
    pub const MEDIA_TYPE: &'static str = "image/jpeg";

    /// A `data:` URL, as Chat Completions takes images.
    pub fn data_url(&self) -> String {
        format!("data:{};base64,{}", Self::MEDIA_TYPE, self.base64)
    }
}

/// Encodes `frame` as a JPEG of `quality` (1..=100), then base64. CPU work: call it off the hot path.
pub fn encode_jpeg(frame: &Frame, quality: u8) -> Result<EncodedImage, FrameError> {
    let mut jpeg = Vec::with_capacity(frame.pixels.len() / 8 + 1024);
    // Width and height were checked to fit u16 in Frame::new.
    Encoder::new(&mut jpeg, quality.clamp(1, 100))
        .encode(&frame.pixels, frame.width as u16, frame.height as u16, ColorType::Rgb)
        .map_err(|e| FrameError::Encode(e.to_string()))?;
    Ok(EncodedImage {
        height: frame.height,
        width: frame.width,
        base64: base64::engine::general_purpose::STANDARD.encode(&jpeg),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(value: u8) -> Frame {
        Frame::new(2, 2, vec![value; 12]).unwrap()
    }

    fn steps(video: &[StampedFrame]) -> Vec<i64> {
        video.iter().map(|f| f.step).collect()
    }

    #[test]
    fn video_keeps_one_frame_per_stride_and_the_newest() {
        let mut store = FrameStore::new(8);
        for step in 0..=21 {
            store.push(step, frame(step as u8)).unwrap();
        }
        assert_eq!(steps(&store.video(0)), vec![0, 8, 16, 21]);
        store.push(24, frame(0)).unwrap();
        assert_eq!(steps(&store.video(0)), vec![0, 8, 16, 24]);
        // Frames arriving every k = 4 steps with stride 2k keep every other one, and the newest.
        let mut store = FrameStore::new(8);
        for step in (0..=20).step_by(4) {
            store.push(step, frame(1)).unwrap();
        }
        assert_eq!(steps(&store.video(0)), vec![0, 8, 16, 20]);
        assert_eq!(store.newest().unwrap().step, 20);
    }

    #[test]
    fn grid_counts_from_the_first_frame() {
        let mut store = FrameStore::new(5);
        for step in [3, 6, 8, 9, 14] {
            store.push(step, frame(1)).unwrap();
        }
        assert_eq!(steps(&store.video(0)), vec![3, 8, 14]);
    }

    #[test]
    fn out_of_order_frames_are_refused() {
        let mut store = FrameStore::new(1);
        store.push(3, frame(1)).unwrap();
        assert_eq!(store.push(3, frame(1)), Err(FrameError::OutOfOrder { step: 3, previous: 3 }));
    }

    #[test]
    fn thinning_keeps_first_and_last() {
        let v: Vec<usize> = (0..10).collect();
        assert_eq!(thin(v.clone(), 0), v);
        assert_eq!(thin(v.clone(), 20), v);
        assert_eq!(thin(v.clone(), 2), vec![0, 9]);
        assert_eq!(thin(v.clone(), 4), vec![0, 3, 6, 9]);
        let five = thin(v.clone(), 5);
        assert_eq!(five.len(), 5);
        assert_eq!((five[0], five[4]), (0, 9));
        for max in 2..10 {
            let t = thin(v.clone(), max);
            assert_eq!(t.len(), max);
            assert!(t.windows(2).all(|w| w[0] < w[1]));
            assert_eq!((t[0], *t.last().unwrap()), (0, 9));
        }
    }

    #[test]
    fn recorded_video_stops_at_the_query_step() {
        let frames: Vec<StampedFrame> = (0..30).map(|s| StampedFrame { step: s, frame: frame(1) }).collect();
        assert_eq!(steps(&video_of(&frames, 10, 25, 0)), vec![0, 10, 20, 25]);
        assert_eq!(steps(&video_of(&frames, 10, 100, 3)), vec![0, 20, 29]);
    }

    #[test]
    fn frame_sizes_are_checked() {
        assert!(matches!(Frame::new(2, 2, vec![0; 11]), Err(FrameError::SizeMismatch { .. })));
        assert!(matches!(Frame::new(0, 2, vec![]), Err(FrameError::BadSize { .. })));
        assert!(matches!(Frame::new(70000, 1, vec![0; 210000]), Err(FrameError::BadSize { .. })));
    }

    #[test]
    fn jpeg_is_base64_of_a_jpeg() {
        let encoded = encode_jpeg(&Frame::new(8, 16, vec![200; 8 * 16 * 3]).unwrap(), 90).unwrap();
        let bytes = base64::engine::general_purpose::STANDARD.decode(&encoded.base64).unwrap();
        assert_eq!(&bytes[..2], &[0xFF, 0xD8], "JPEG start-of-image marker");
        assert!(encoded.data_url().starts_with("data:image/jpeg;base64,/9j/"));
    }
}
