"""Stage-wise training: the LightningModule-like `CascadeModule`, its data module, the trainer."""
