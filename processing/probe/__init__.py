"""processing/probe"""
