import sys

from services.camera.service import main

sys.exit(main(sys.argv[1:]))
