"""The live preview (``edge run --preview HOST:PORT``, config ``preview:``): a small HTTP server
showing what the loop sees. :mod:`edge.preview.hub` takes each frame from the loop and encodes
the annotated JPEGs in its own thread; :mod:`edge.preview.server` serves the page, the MJPEG
stream and the status JSON; :mod:`edge.preview.address` parses ``HOST:PORT``. Importing this
package imports nothing else."""
