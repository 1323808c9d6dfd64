"""Evaluation tables from generation dumps: NAVSIM PDMS (+ best-of-N), WaymoE2E RFS per scenario cluster."""
