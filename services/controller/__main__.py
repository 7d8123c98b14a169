from common.node import run
from services.controller.node import main

run(main, "controller")
