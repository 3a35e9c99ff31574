"""The fusion of paper Sec. II.C: the appearance-update gate and the pose UKF."""
