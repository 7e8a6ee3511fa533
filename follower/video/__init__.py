"""Frame sources (RTSP, SDP/RTP, simulated) and the one preprocessing function every image goes through."""
