"""The VLM: loading, the families vla0 knows, devices and precision, the decode loop."""
