from glob import glob

from setuptools import find_packages, setup

package_name = 't2s_controller'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='T2S-MPC developers',
    maintainer_email='dev@t2s-mpc.invalid',
    description='Real-time-iteration CasADi MPC node with a learned residual model.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'controller_node = t2s_controller.controller_node:main',
            'estimator_node = t2s_controller.estimator_node:main',
        ],
    },
)
