"""Trajectory evaluation (paper IV-B): APE per frame in UTM metres, mean/median APE, recall at 3/5/10 m, FPS."""
