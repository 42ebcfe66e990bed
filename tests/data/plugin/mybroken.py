raise ImportError("this plug-in is never to be imported by a run that does not name it")
