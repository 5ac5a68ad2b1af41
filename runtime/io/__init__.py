"""Reading and writing what users hand in and get back: clip directories, EXR frames, env maps, footage."""
