from grasp_stabilizer.services.trainer.node import main

main()
