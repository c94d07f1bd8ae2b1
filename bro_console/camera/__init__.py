"""Camera sources and the one depth-image -> point-cloud path shared by simulator and real cameras."""
