//! MLX90640 thermal array over I2C (driver being written).
