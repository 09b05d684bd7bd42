//! A provider-neutral request: the ordered text and image parts of one user message.

use std::sync::Arc;

use crate::frames::EncodedImage;

/// One part of the user message.
#[derive(Debug, Clone, PartialEq)]
pub enum Part {
    /// Text.
    Text(String),
    /// A JPEG image (shared: an ensemble's variants reuse the same encoded frames).
    Image(Arc<EncodedImage>),
}

/// The one user message of a query, in the order the model sees it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Prompt {
    /// The parts.
    pub parts: Vec<Part>,
}

impl Prompt {
    /// Appends text.
    pub fn text(&mut self, text: impl Into<String>) {
        self.parts.push(Part::Text(text.into()));
    }

    /// Appends images.
    pub fn images<'a>(&mut self, images: impl IntoIterator<Item = &'a Arc<EncodedImage>>) {
        self.parts.extend(images.into_iter().cloned().map(Part::Image));
    }

    /// How many images the message holds.
    pub fn image_count(&self) -> usize {
        self.parts.iter().filter(|p| matches!(p, Part::Image(_))).count()
    }
}
