"""processing/daemon"""
