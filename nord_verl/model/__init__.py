"""Checkpoint preparation for NoRD (TRAJ tokens, Hewitt init, codebook record); `tiny` builds test models."""
