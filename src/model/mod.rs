//! Trained models on disk: safetensors weights plus a JSON model card.

pub mod normaliser;
pub mod tensor_file;
