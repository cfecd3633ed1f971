"""Datasets on disk: the OPV2V camera-track layout (writer and loader) and CARLA conversions."""
