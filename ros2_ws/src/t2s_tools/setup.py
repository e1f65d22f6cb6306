from glob import glob

from setuptools import find_packages, setup

package_name = 't2s_tools'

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
    description='MCAP recorder, player, analysis and topic introspection for the T2S-MPC stack.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'recorder_node = t2s_tools.nodes.recorder_node:main',
            'composed = t2s_tools.nodes.composed:main',
            'viz_node = t2s_tools.nodes.viz_node:main',
            'live = t2s_tools.live.bridge:main',
        ],
    },
)
