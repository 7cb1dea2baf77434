//! Loaders for Oxford RobotCar, Nordland and TartanAir in their real on-disk formats, and their positive-pair rules.
