"""rig/cli"""
