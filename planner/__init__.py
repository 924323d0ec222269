"""Longest-pitch planner: stage 1 release state, stage 2 VHC swing (Kolyubin and Shiriaev)."""
