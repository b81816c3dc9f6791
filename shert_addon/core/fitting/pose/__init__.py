"""MediaPipe Pose (Google, Apache-2.0 models) without mediapipe: a numpy / scipy TFLite
runtime (flatbuffer, tflite_model, tflite_ops, interpreter) and the static-image pose
pipeline around it (image_crop, detection, landmarks, blazepose); model_files finds the
two .tflite files."""
