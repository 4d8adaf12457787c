"""The camera side of person following: stereo geometry (stereo), Haar detection and
stereo sizes in metres (detect), CamShift between detections (camshift), the target's
feature model (features), the people a camera saw and the tracks they are given to (seen),
camera sources (sources) and Foxglove images (foxglove_image).

Pure modules (arrays in, arrays out) except sources, which reads files and cameras.
Needs opencv-python-headless < 5 (OpenCV 5 dropped the Haar cascades)."""
