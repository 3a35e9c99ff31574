"""Device I/O only: IMU nodes (serial, I2C), cameras (V4L2, RTSP, file) and the simulated rig."""
