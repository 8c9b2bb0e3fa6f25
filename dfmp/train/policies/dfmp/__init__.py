"""DFMP, the Discrete Flow Matching Policy: ``flow`` holds the CTMC math, ``policy`` the network."""
