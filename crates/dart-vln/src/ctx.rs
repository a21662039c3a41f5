//! What every subcommand is given besides its own flags.

use std::path::PathBuf;

/// Options every subcommand shares.
pub struct Ctx {
    pub data: Option<PathBuf>,
    pub quiet: bool,
}

impl Ctx {
    pub fn data_dir(&self) -> anyhow::Result<vln_data::DataDir> {
        Ok(vln_data::DataDir::locate(self.data.as_deref())?)
    }
}
