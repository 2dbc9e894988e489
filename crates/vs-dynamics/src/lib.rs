//! vs-dynamics: features pyramid, bilinear feature dynamics, Adam training and the servo
//! (SPEC sections 2-4). This is the crate an onboard controller embeds: it depends on no
//! simulator, renderer, Python or torch.

pub mod servo;
