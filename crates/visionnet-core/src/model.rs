//! VisionNet: the interaction and prediction networks together.
