"""S-MSP, the dense baseline, smooth STL robustness, training and evaluation."""
