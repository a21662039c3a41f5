//! What the real-data tests of this crate share: the data folder and the text encoder, found as
//! the CLI finds them; a missing one fails the test.

use std::path::PathBuf;
use vln_data::DataDir;

pub fn data() -> DataDir {
    DataDir::locate(None).expect("benchmark data (../shared/data) is required for this test")
}

pub fn encoder_dir() -> PathBuf {
    vln_data::locate_text_encoder(None)
        .expect("text encoder (../shared/models/minilm-l6) is required for this test")
}
