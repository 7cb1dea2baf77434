//! Procedural benchmark worlds written in the RobotCar, Nordland and TartanAir formats.
