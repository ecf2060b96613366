"""The occlusion stage: what decides a sample (config), whose view and when (egos), the anchors that
fill the occlusions, the labels hidden agents give them, the samples assembled from them, and the
stage that writes a samples dataset (occlude)."""
