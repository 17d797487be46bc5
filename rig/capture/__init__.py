"""rig/capture"""
