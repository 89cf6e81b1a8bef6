"""Zernike wavefront sensor model, detector, calibration and the WFS node."""
