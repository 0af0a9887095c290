import sys

from services.offboard.service import main

sys.exit(main(sys.argv[1:]))
