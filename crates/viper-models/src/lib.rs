//! VGG-19, GeM, NetVLAD, DINOv2 and AnyLoc on candle, with weight import.
