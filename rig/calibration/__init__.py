"""rig/calibration"""
